"""Run one command, report its wall time and peak resident memory (of the child process tree).

Usage: python measure.py LABEL -- CMD ARGS...   (prints one JSON line)
"""
import json
import resource
import subprocess
import sys
import time

label = sys.argv[1]
cmd = sys.argv[sys.argv.index("--") + 1:]
t0 = time.perf_counter()
r = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
wall = time.perf_counter() - t0
if r.returncode != 0:
    sys.stderr.write(r.stderr)
    sys.exit(f"{label}: command failed with {r.returncode}")
rss_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(json.dumps({"label": label, "wall_s": wall, "max_rss_mb": rss_kb / 1024.0}))
