"""``python -m casf.cli``: the `casf` command."""

from casf.cli import main

main()
