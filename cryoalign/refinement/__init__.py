"""Gold-standard refinement of poses and map, for single particles and subtomograms, in memory.

``config`` (the options), ``state`` (what carries over between iterations, and the
history), ``plan`` (what an iteration searches), ``estep`` (the pose search of one half,
chunk by chunk), ``iteration`` (one iteration: E-step, M-step, next references),
``schedule`` (global or local, convergence, the loop), ``particle_data`` (images or
subtomograms), ``noise`` (the noise model), ``calibration`` (the likelihood's scale),
``backend`` (in process or on dask), ``memory`` (chunk size for a memory budget). Files
and run folders are :mod:`cryoalign.runs`' job.
"""
