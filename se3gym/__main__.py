"""``python -m se3gym ...`` is the ``se3gym`` command."""
from se3gym.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
