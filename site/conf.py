"""Sphinx configuration of the reader's site, built by ``make site`` (``python -m rlcourse.site``).

The sources are staged by ``rlcourse.site`` into ``build/site-src/``: the lectures executed by
papermill, the labs in their student versions, the benchmarks' records and the guides taken
from the README. myst-nb renders the notebooks as they are and never runs a kernel. MathJax 3
is copied into the site by sphinx-mathjax-offline, so a page needs no network at all.
"""

project = "rlcourse"
author = "the rlcourse authors"
copyright = "the rlcourse authors"

extensions = ["myst_nb", "sphinx.ext.mathjax", "sphinx-mathjax-offline"]
exclude_patterns = ["_build", "**.ipynb_checkpoints", "jupyter_execute"]

# Notebooks arrive executed; their stderr (kernel warnings, progress bars) is not for readers.
nb_execution_mode = "off"
nb_merge_streams = True
nb_output_stderr = "remove"

myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_dmath_double_inline = True
myst_heading_anchors = 3

# The local copy, never the CDN default: without the package the build fails instead of
# quietly publishing pages that need the internet.
mathjax_path = "mathjax/tex-chtml.js"
mathjax3_config = {"tex": {"inlineMath": [["\\(", "\\)"]], "displayMath": [["\\[", "\\]"]],
                           "processEscapes": True}}

html_theme = "sphinx_book_theme"
html_title = "rlcourse: deep reinforcement learning"
html_theme_options = {
    "repository_url": "",
    "use_repository_button": False,
    "use_download_button": True,
    "show_toc_level": 2,
    "launch_buttons": {},
    "analytics": {},
}
# Without a default the theme logs "invalid theme mode" on a reader's first visit.
html_context = {"default_mode": "light"}
html_copy_source = True
html_show_sourcelink = False
html_last_updated_fmt = None
# A local icon, so that browsers do not ask the server for a missing /favicon.ico.
html_favicon = "favicon.svg"
