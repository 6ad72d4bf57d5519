"""``python -m vismem.tools.report RUN_DIR``: the same as ``vismem report RUN_DIR``."""

import sys

from vismem.tools.cli import main

sys.exit(main(["report", *sys.argv[1:]]))
