"""Baselines a user would pick instead of a learned policy: solver-based rolling-horizon
plans (`routing` builds the instance every solver shares), a clairvoyant plan, and
heuristic variants. Heavy solvers are imported only by the module that uses them."""
