"""Test-wide settings.

One torch thread: the tests use small tensors, for which thread start-up costs more than it saves (and
on a shared 2-core machine two threads per process make tiny ops 10-25x slower). ``make test`` runs one
test file per core (pytest-xdist), so every process the tests start (notebook kernels, their Dask
workers, the CLI in a subprocess) gets one thread too, through ``OMP_NUM_THREADS``, which torch reads
when it starts. Progress bars off.
Fitted SDFs of mesh files are cached in a temporary folder, never in the user's cache (EFIS_CACHE).
"""
import os
import tempfile

import torch

torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("EFIS_PROGRESS", "0")
os.environ.setdefault("EFIS_CACHE", tempfile.mkdtemp(prefix="efis_nb_test_cache_"))
