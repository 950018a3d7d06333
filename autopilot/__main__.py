"""`python -m autopilot`: the same as `quadmpc autopilot`."""

import sys

from quadmpc.cli import main

if __name__ == "__main__":
    sys.exit(main(["autopilot", *sys.argv[1:]]))
