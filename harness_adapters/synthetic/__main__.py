"""``python -m harness_adapters.synthetic OUT_DIR [--seed N] [--houses N]``: write a synthetic world."""
from .world import main

if __name__ == "__main__":
    main()
