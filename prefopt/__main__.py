"""``python -m prefopt``: the ``prefopt`` command."""

from prefopt.cli import main

if __name__ == "__main__":
    main()
