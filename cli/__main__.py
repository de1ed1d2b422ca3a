"""``python -m cli``: the same as the ``hyperdcm-pipe`` console script."""

from cli.entry import main

main()
