"""DPD validation experiments and their reference data (``bench/dpd_validation.py`` runs them)."""
