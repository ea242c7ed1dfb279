"""What every command line shares: one help style, and an ordinary mistake reported as one line, exit 2.

A newcomer's typo should not cost a usage block or a traceback: ``Parser.error`` prints ``prog: error: ...`` and
points at ``--help``, ``fail`` does the same for a ``ConfigError`` (field, value, what is allowed), and the
``writable_*`` checks refuse an output path up front, before minutes of work are spent on a file that cannot be
written. No rclpy here.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import textwrap
from pathlib import Path
from typing import NoReturn

from abf_ros.errors import ConfigError


class HelpFormatter(argparse.HelpFormatter):
    """Descriptions wrapped paragraph by paragraph (blank lines and indented lines kept), and each flag's default
    added where its help does not state one."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        out = []
        for para in text.split("\n\n"):
            if any(line.startswith(" ") for line in para.splitlines()):
                out.append(textwrap.indent(para, indent))
            else:
                out.append(textwrap.fill(" ".join(para.split()), width, initial_indent=indent,
                                         subsequent_indent=indent))
        return "\n\n".join(out)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        # By identity: 0 and 1.0 compare equal to False and True, and their defaults are worth showing.
        quiet = action.default is None or isinstance(action.default, bool) or action.default in ("", [],
                                                                                                 argparse.SUPPRESS)
        if "default" in text.lower() or quiet or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """argparse with our help style and one-line errors."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _Deprecated(argparse.Action):
    """A flag's old spelling: stores like the new one, and says once which one to use."""

    def __init__(self, *args, new: str, **kwargs) -> None:
        self.new = new
        super().__init__(*args, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"{parser.prog}: warning: {option_string} for the network is deprecated and goes in the next release: "
              f"use {self.new} ({option_string} names the sde|dpd world, as in abf-run)", file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_geometry_argument(parser: argparse.ArgumentParser, dest: str = "geometry", **kwargs) -> None:
    """``--geometry NAME_OR_NPZ``: the capillary network, as every command calls it; ``--world``, its old
    spelling in abf-eval, abf-train, abf-figures and abf-replay, still works for one release."""
    parser.add_argument("--geometry", dest=dest, metavar="NAME_OR_NPZ", **kwargs)
    parser.add_argument("--world", dest=dest, action=_Deprecated, new="--geometry", default=argparse.SUPPRESS,
                        help=argparse.SUPPRESS, type=kwargs.get("type"))


def fail(prog: str, error: Exception | str) -> NoReturn:
    """One line on stderr, exit 2: how a command reports a value it refuses."""
    print(f"{prog}: error: {error}", file=sys.stderr)
    raise SystemExit(2)


def writable_file(field: str, path: str | Path) -> Path:
    """``path`` if a file can be written there (its folders are made); else ConfigError naming the cause."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(field, str(p), "a file path, not a folder")
    existed = p.exists()
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with open(p, "ab"):
            pass
    except OSError as e:
        raise ConfigError(field, str(p), f"a file this user can write ({e.strerror or e})") from None
    if not existed:
        p.unlink()
    return p


def writable_folder(field: str, path: str | Path) -> Path:
    """``path`` made if need be and checked by writing a scratch file into it; else ConfigError."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=p):
            pass
    except OSError as e:
        raise ConfigError(field, str(p), f"a folder this user can write ({e.strerror or e})") from None
    return p
