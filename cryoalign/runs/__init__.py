"""The library's entry points: refinements and simulated datasets, from files or arrays, into
result objects and run folders (:func:`cryoalign.refine`, :func:`cryoalign.sta`,
:func:`cryoalign.evaluate_run`)."""
