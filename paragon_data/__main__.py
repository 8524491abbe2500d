"""``python -m paragon_data`` runs the ``paragon-data`` command line."""

from paragon_data.cli import main

if __name__ == "__main__":  # spawned worker processes import this module too
    main()
