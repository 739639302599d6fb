"""``python -m efis_nb``: the command line, :mod:`efis_nb.runs.cli`."""
import sys

from efis_nb.runs.cli import main

if __name__ == "__main__":
    sys.exit(main())
