"""Reference implementations exported from the solution notebooks (see ``rlcourse.export``).

Each ``labNN_slug.py`` here is generated; edit the notebook, then run ``make export``.
"""
