import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

try:
    import torch
except ImportError:  # the runtime's tests run without torch
    torch = None
else:
    torch.set_num_threads(1)
