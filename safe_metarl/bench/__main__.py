"""`python -m safe_metarl.bench`: see `safe_metarl.bench`."""

from safe_metarl.bench.cli import main

if __name__ == "__main__":
    main()
