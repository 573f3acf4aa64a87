"""The multi-host example on four virtual hosts (network namespaces joined by a virtual switch, root only):
each host runs `skylane up --config deploy/multihost/<its config>`, as it is (clients of the router on host A)
and with gossiping peers; an operator on A measures how long until every service is live, the lockstep RTF
across the hosts, a take-off of vehicle 2 (host D) over MAVLink on Zenoh, and the status of every service.

    .venv/bin/python bench/multihost_netns.py [--seconds 10] [--modes client peer] [--json FILE]
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from services.bench.netns import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
