"""``python -m patchalign`` (also what ``torchrun -m patchalign train`` runs)."""

from patchalign.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
