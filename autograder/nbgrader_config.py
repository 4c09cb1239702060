"""nbgrader configuration for the course: ``solutions/`` is the source, ``labs/`` the release.

nbgrader reads this file when it runs in this folder, so the Makefile runs
``cd autograder && nbgrader ...``. Two variables let tests and instructors point it elsewhere:

* ``RLCOURSE_COURSE_ROOT``: the course root (default: the checkout above this folder);
* ``RLCOURSE_GRADEBOOK``: a SQLAlchemy URL for the gradebook, for example
  ``postgresql://user@host/course`` (default: ``sqlite:///<root>/gradebook.db``).
"""

import os
from pathlib import Path

c = get_config()  # noqa: F821 (provided by traitlets when it loads this file)

root = Path(os.environ.get("RLCOURSE_COURSE_ROOT", Path(__file__).resolve().parent.parent))
c.CourseDirectory.root = str(root)
c.CourseDirectory.source_directory = "solutions"
c.CourseDirectory.release_directory = "labs"
c.CourseDirectory.db_url = os.environ.get("RLCOURSE_GRADEBOOK",
                                          f"sqlite:///{root / 'gradebook.db'}")
c.CourseDirectory.ignore = [".ipynb_checkpoints", "*.pyc", "__pycache__", "feedback", ".DS_Store"]

c.ClearSolutions.code_stub = {"python": "# YOUR CODE HERE\nraise NotImplementedError()"}
c.ClearSolutions.text_stub = "YOUR ANSWER HERE"

# Grading runs the notebooks in fast mode (RLCOURSE_FAST=1 in the grader's environment); a cell
# still gets up to 10 minutes, since a CEM check trains for real.
c.Execute.timeout = 600
c.Execute.interrupt_on_timeout = True
