"""``python -m mpc_privacy_attack.studies.bench``: :func:`~mpc_privacy_attack.studies.bench.runner.main`."""

from __future__ import annotations

import sys

from mpc_privacy_attack.studies.bench.runner import main

sys.exit(main())
