"""``mpc-privacy`` command line (placeholder)."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``mpc-privacy``."""
    print("mpc-privacy: session | analyze | figures | bench (arriving with the ROS-system issue)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
