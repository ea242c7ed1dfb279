"""Learning the navigation policy: V-RACER with ReF-ER (``vracer``), its training command ``abf-train``
(``train``) and the learned-policy file format (``policy``)."""
