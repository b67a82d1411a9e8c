"""The benchmarks of `eciton bench` and what only they need: floors, echo agents, spinners.

Nothing outside `eciton bench` (deploy/bench_cmd.py) imports this package; the launcher offers
it one extension point (deploy/launcher.py's docstring) and knows nothing else of it.
"""
