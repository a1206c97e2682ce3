"""The console hands freed memory back: glibc's heap and pyarrow's pool (server.heap)."""
from __future__ import annotations

import subprocess
import sys

CHILD = """
import sys, numpy as np, pyarrow as pa, pyarrow.parquet as pq
from server.heap import return_freed_memory

def rss_mb():
    for line in open('/proc/self/status'):
        if line.startswith('VmRSS'):
            return int(line.split()[1]) / 1024

path = sys.argv[1]
start = rss_mb()
# What a recording save does: read the data file, append the new episode, write it all again.
rows = pa.table({"image": [np.random.default_rng(0).bytes(40_000) for _ in range(2000)]})
pq.write_table(rows, path)
del rows
for _ in range(2):
    t = pq.read_table(path)
    pq.write_table(pa.concat_tables([t, t.slice(0, 100)]), path)
    del t
held = rss_mb()
return_freed_memory()
print(start, held, rss_mb())
"""


def test_freed_pyarrow_buffers_go_back_to_the_system(tmp_path):
    out = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path / "data.parquet")], capture_output=True,
                         text=True, check=True).stdout.split()
    base, held, after = map(float, out)
    assert held - base > 100, f"the rewrite held only {held - base:.0f} MB: the check would prove nothing"
    assert after - base < 0.3 * (held - base), f"RSS {base:.0f} -> {held:.0f} -> {after:.0f} MB after the release"
