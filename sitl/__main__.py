"""`python -m sitl`: the same as `quadmpc sitl`."""

import sys

from quadmpc.cli import main

if __name__ == "__main__":
    sys.exit(main(["sitl", *sys.argv[1:]]))
