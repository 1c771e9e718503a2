"""Keep DDS traffic of a test run or demo on this machine and on a domain of its own.

No ROS import here: this runs before ``rclpy.init`` so that the environment it sets is seen by
the middleware of this process and inherited by the nodes it starts.
"""

from __future__ import annotations

import fcntl
import os
from typing import IO

#: ROS domain ids handed out (Fast DDS maps domain d to UDP ports 7400 + 250 d + ...;
#: 1..101 keeps every port below the ephemeral range)
DOMAIN_IDS = range(1, 102)

_LOCK_DIR = "/tmp"
_held: list[IO[str]] = []


def claim_domain_id(seed: int | None = None) -> int:
    """Reserve a ROS domain id no other live run on this machine holds, and export it.

    Tries ids starting from one derived from ``seed`` (default: this process id) and keeps an
    exclusive ``flock`` on ``/tmp/needle_planner-ros-domain-<id>.lock`` for the rest of this
    process's life, so concurrent runs (parallel test sessions, a demo) never share a domain.
    Sets ``ROS_DOMAIN_ID`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` in ``os.environ``
    (child processes inherit them).

    Parameters
    ----------
    seed : int, optional
        Where to start the search; defaults to ``os.getpid()``.

    Returns
    -------
    int
        The domain id, in ``DOMAIN_IDS``.

    Raises
    ------
    RuntimeError
        When every id is held by another live process.
    """
    start = os.getpid() if seed is None else seed
    n = len(DOMAIN_IDS)
    for k in range(n):
        domain = DOMAIN_IDS[(start + k) % n]
        path = os.path.join(_LOCK_DIR, f"needle_planner-ros-domain-{domain}.lock")
        handle = open(path, "a+", encoding="utf-8")  # noqa: SIM115 - held for process life
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        _held.append(handle)
        os.environ["ROS_DOMAIN_ID"] = str(domain)
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        return domain
    raise RuntimeError(f"every ROS domain id in {DOMAIN_IDS} is held by another run")
