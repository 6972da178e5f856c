"""How the kernels are compiled, and why.

* Parallel kernels are ``prange`` loops over fixed blocks of ``BLOCK`` items, each block handled by a
  serial worker. The worker's helpers are inlined at numba IR level (``inline="always"``); inside a
  parfor body numba's array analysis rejects such inlined helpers, and a helper left as an LLVM call
  receives its namedtuple of arrays by value (hundreds of bytes per call). Blocks do not depend on the
  thread count, and each item is computed on its own, so results do not either.
* Hot kernels are compiled without numba's reference counting (``_nrt=False``): they allocate nothing,
  and with it numba emits atomic incref/decref pairs for every array handed to an inlined helper
  (measured: 60x slower wall loop).
* numba's on-disk cache (``cache=True``) keys a kernel on its own source file only. A kernel that
  calls or inlines a helper from another module (``integrator.run_chunk`` -> ``bonds``,
  ``_quaternion``) keeps its cached machine code when only the helper's file changes: after editing
  such a helper, delete ``engine/__pycache__/*.nbi`` and ``*.nbc`` before testing or timing (a fresh
  checkout, as in CI, has no cache). Measured the hard way: a bond-kernel change timed in isolation
  but not end to end, because ``run_chunk`` still ran the cached old one.
* Arrays written in a parfor body must be bound to locals first: numba 0.68 drops writes made through
  a namedtuple attribute inside a parfor body (``tests/test_determinism.py`` checks our kernels keep
  their writes).
"""
BLOCK = 256
