"""`ray start` with loopback kept as loopback (Ray turns 127.0.0.1 into the interface address)."""
import sys
import ray._private.services as services

services.resolve_ip_for_localhost = lambda host: host
from ray.scripts.scripts import main  # noqa: E402

sys.argv[0] = "ray"
sys.exit(main())
