"""Act 2 planning (SPEC §6): CEM over bounded residuals (`cem`), imagined rollouts (`dynamics`)."""
