"""20 concurrent clients asking the dashboard questions for 60 s; prints one JSON line.

Against a running server (`whydrive serve ...`): python benchmarks/serve_load.py --url URL
Or start one, run 3 times, report the medians and verify the log afterwards:
    python benchmarks/serve_load.py --serve MODEL_DIR --repeats 3
"""

from whydrive.serve.load import main

if __name__ == "__main__":
    main()
