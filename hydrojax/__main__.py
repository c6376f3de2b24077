"""``python -m hydrojax``: the same command line as the ``hydrojax`` script."""
from hydrojax.cli import main

if __name__ == "__main__":
    main()
