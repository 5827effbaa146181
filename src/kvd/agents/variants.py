"""Names of the paper's ablation variants (import-light, for the CLI; the table is in sac.py)."""

VARIANT_NAMES = ("baseline", "pc", "pc+eo", "pc+pnr", "kvd")
