"""``python -m pdmcli`` = ``pdm`` (also what ``torchrun -m pdmcli`` runs)."""

from .cli import main

if __name__ == "__main__":
    main()
