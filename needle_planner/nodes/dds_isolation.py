"""Keep DDS traffic of a test run or demo on this machine and on a domain of its own.

Only when the user has not chosen: a ``ROS_DOMAIN_ID`` or ``ROS_AUTOMATIC_DISCOVERY_RANGE``
already set in the environment is kept (so a demo can be watched from the user's own domain,
or from another machine); an unset one is claimed (a free domain id) or set (``LOCALHOST``).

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
    """The ROS domain id of this run: the user's ``ROS_DOMAIN_ID``, else a free one, claimed.

    A ``ROS_DOMAIN_ID`` set (non-empty) in the environment is returned as it is. Otherwise ids
    are tried starting from one derived from ``seed`` (default: this process id), and an
    exclusive ``flock`` on ``/tmp/needle_planner-ros-domain-<id>.lock`` is kept for the rest of
    this process's life, so concurrent runs (parallel test sessions, a demo) never share a
    domain; ``ROS_DOMAIN_ID`` is exported. ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is set to
    ``LOCALHOST`` unless the user set it. Child processes inherit both.

    Parameters
    ----------
    seed : int, optional
        Where to start the search; defaults to ``os.getpid()``.

    Returns
    -------
    int
        The domain id (the user's, or one of ``DOMAIN_IDS``).

    Raises
    ------
    RuntimeError
        When every id is held by another live process.
    """
    if not os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"):
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    user = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if user:
        return int(user)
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
        return domain
    raise RuntimeError(f"every ROS domain id in {DOMAIN_IDS} is held by another run")
