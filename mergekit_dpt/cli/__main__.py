"""``python -m mergekit_dpt.cli`` runs the ``dptmerge`` command line."""

from mergekit_dpt.cli import main

main()
