"""The paper's decisional recipe (section II-F, III-D): feasibility metrics (FM, PFM, AF) and LMPC/NMPC choice."""
