"""The Monte Carlo engine's parts, one job each (the chunk loop itself is :mod:`carx_jax.montecarlo`).

* :mod:`~carx_jax.engine.plan`: checks the configs and decides everything before compiling;
* :mod:`~carx_jax.engine.groups`: which conditions share one compiled program, and their params;
* :mod:`~carx_jax.engine.program`: the compiled programs of a chunk (plant constants, noise, time scans);
* :mod:`~carx_jax.engine.tally`: per-episode totals in the scan, per-step sums on the device;
* :mod:`~carx_jax.engine.budget`: chunk sizes and the memory a chunk needs;
* :mod:`~carx_jax.engine.collect`: each job's results on the host, and its chunk files;
* :mod:`~carx_jax.engine.runfolder`: run folders: fingerprints, chunk files, the folder's one owner;
* :mod:`~carx_jax.engine.progress`: the progress bar and log lines;
* :mod:`~carx_jax.engine.process`: the process around JAX (host devices, compilation cache).
"""
