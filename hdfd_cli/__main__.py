"""`python -m hdfd_cli` (and `torchrun -m hdfd_cli`) entry point."""

from hdfd_cli.cli.app import main

if __name__ == "__main__":
    main()
