"""`python -m ultrahit` runs the command line (same as the `ultrahit` console script)."""

from ultrahit.cli.main import main

if __name__ == "__main__":
    raise SystemExit(main())
