"""`python -m ground_station`: the same as `quadmpc ground-station`."""

import sys

from quadmpc.cli import main

if __name__ == "__main__":
    sys.exit(main(["ground-station", *sys.argv[1:]]))
