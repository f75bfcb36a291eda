"""Act 2 planning: CEM over bounded residuals (`cem`), the learned ensemble's and the simulator's
imagined rollouts (`ensemble`, `simulator`) and what they share (`dynamics`)."""
