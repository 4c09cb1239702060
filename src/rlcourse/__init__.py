"""rlcourse: the support library of the open deep RL course.

Modules:
    mdp:        finite MDPs as arrays ``P[s, a, s']``, ``R[s, a, s']``.
    sampling:   the trajectory record, seeding, the fast-mode switch, and seeded runs in
                parallel processes (``run_many``).
    policies:   parameterized policies (re-exported from the lab 01 reference).
    plotting:   learning curves against environment steps.
    video:      an episode rendered headless and shown inline.
    checks:     the visible checks that graded cells call, ``check("lab01.rollout", rollout)``.
    reference:  code exported from the solution notebooks (generated, never edited by hand).
"""

from __future__ import annotations

from rlcourse.sampling import Trajectory, fast_mode, run_many, seed_everything

__all__ = ["Trajectory", "fast_mode", "run_many", "seed_everything"]
__version__ = "0.1.0"
