from vismem.tools.sequences.cli import main

raise SystemExit(main(prog="python -m vismem.tools.sequences"))
