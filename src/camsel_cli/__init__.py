"""The command-line layer: the `camsel` command and its sub-commands, above the four packages
(sim, camnode, coordinator and the shared kernel camsel), which it may import; none of them
imports it."""

import os

# One OpenBLAS thread in `camsel` and in the processes it starts, unless the user chose
# otherwise; read when numpy is first imported, which is below. No per-frame path makes a BLAS
# call large enough to be threaded, so a second thread only costs each process ~0.1 s of CPU to
# start, and a launcher that runs one thread can fork its nodes' spawner (camsel.spawner).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
