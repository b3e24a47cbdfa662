"""`python -m swarm`: the same CLI; supervised children arrange to die with their parent before
anything else (see swarm.runtime.node.die_with_parent)."""

import sys

if "--supervised" in sys.argv:
    from swarm.runtime.node import die_with_parent

    die_with_parent()

from swarm.apps.cli import main  # noqa: E402

main()
