"""20 concurrent clients asking the dashboard questions for 60 s; prints one JSON line.

Start a server first (`whydrive serve ...`), then: python benchmarks/serve_load.py --url URL
"""

from whydrive.serve.load import main

if __name__ == "__main__":
    main()
