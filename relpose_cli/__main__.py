"""`python -m relpose_cli` (also the script torchrun runs: `torchrun -m relpose_cli train ...`)."""

from relpose_cli.cli.app import main

main()
