"""Run reports: one HTML page per refinement run folder (:mod:`cryoalign.report.html`)."""
