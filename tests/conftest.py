import os

# 2-core CI machines: keep torch from oversubscribing when tests run
os.environ.setdefault("OMP_NUM_THREADS", "2")
