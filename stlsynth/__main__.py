"""``python -m stlsynth``."""

from stlsynth.cli import main

if __name__ == "__main__":
    main()
