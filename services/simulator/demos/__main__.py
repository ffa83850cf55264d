"""A demo-collection worker subprocess: `python -m services.simulator.demos SPEC_JSON`."""

import json
import sys

from services.simulator.demos.collection import worker_main

if __name__ == "__main__":
    worker_main(json.loads(sys.argv[1]))
