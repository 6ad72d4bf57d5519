"""``python -m vismem.tools.report RUN_DIR``: the same as ``vismem report RUN_DIR``."""

import sys

from vismem.tools.report.command import main

sys.exit(main(prog="python -m vismem.tools.report"))
