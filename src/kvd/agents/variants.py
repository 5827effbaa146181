"""Names of the ablation variants (import-light, for the CLI; the table is in sac.py)."""

#: The paper's ablation (Table I), in its order.
VARIANT_NAMES = ("baseline", "pc", "pc+eo", "pc+pnr", "kvd")
#: Further variants kvd offers beside the paper's (not in the default ablation).
EXTRA_VARIANT_NAMES = ("kvd+state", "state")
#: Every variant ``kvd train`` accepts.
ALL_VARIANT_NAMES = VARIANT_NAMES + EXTRA_VARIANT_NAMES
