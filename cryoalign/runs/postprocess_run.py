"""Post-processing of two unfiltered half maps under a solvent mask (``cryoalign
postprocess``; RELION's ``relion_postprocess``): the mask-corrected FSC and resolution, the
sharpened map, optionally the local resolution, and the files a user publishes from.

Layout of ``DIR``::

    postprocess.json          resolutions, B-factor, Guinier fit, mask SHA-256, seed, inputs
    postprocess.star          the same in RELION's postprocess.star blocks (general, fsc, guinier)
    fsc.csv, fsc.png          unmasked, masked, phase-randomised masked and corrected FSC
    guinier.csv, guinier.png  ln|F| against 1/d^2 before and after weighting and sharpening
    postprocess.mrc           the sharpened map (unmasked); postprocess_masked.mrc: x the mask
    central_slices.png        the sharpened masked map
    local_resolution.mrc, local_resolution.png   with ``local_resolution``
    report.html               one page with all of it
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from cryoalign import __version__
from cryoalign.errors import InputError
from cryoalign.io.fsc_table import write_columns_csv, write_fsc_csv
from cryoalign.io.mrc import write_map
from cryoalign.io.mtf import read_mtf
from cryoalign.io.rundir import file_identity, write_json
from cryoalign.runs.inputs import PathLike, read_map_pair, read_solvent_mask
from cryoalign.validate.band_local_resolution import SMOOTHING_WAVELENGTHS, band_local_resolution
from cryoalign.validate.local_resolution import METHODS, SAMPLING_ANGSTROM, LocalResolution, local_resolution
from cryoalign.validate.mask_correction import (
    RANDOMISE_AT_FSC,
    MaskedFSC,
    mask_corrected_fsc,
    relion_final_resolution,
    relion_fsc_choice,
)
from cryoalign.validate.sharpening import FIT_LOW_RESOLUTION_ANGSTROM, Sharpened, sharpen

log = logging.getLogger("cryoalign.postprocess")

RESULT_FILE = "postprocess.json"


@dataclass(frozen=True)
class PostprocessConfig:
    """Options of :func:`postprocess`.

    ``bfactor`` (Å^2, negative sharpens): ``None`` fits it to the Guinier plot between
    ``fit_low_resolution_angstrom`` and ``fit_high_resolution_angstrom`` (``None``: Nyquist).
    ``randomise_at_fsc``: phases are randomised from where the unmasked FSC falls below it.
    ``seed``: the random phases. ``local_resolution``: also measure it, by ``locres_method``
    ``"band"`` (:func:`~cryoalign.validate.band_local_resolution.band_local_resolution`,
    window ``locres_smoothing_wavelengths``) or ``"window"`` (RELION's windowed FSC,
    :func:`~cryoalign.validate.local_resolution.local_resolution`, with
    ``locres_sampling_angstrom``, ``locres_radius_angstrom`` (``None``: half the sampling)
    and ``locres_edge_angstrom`` (``None``: the sampling)).
    ``detector_pixel_angstrom``: the MTF table's pixel (``None``: the maps').
    ``force_mask``: report and sharpen with the corrected masked FSC even where the unmasked
    one reaches further (RELION's ``--force_mask``)."""

    bfactor: float | None = None
    fit_low_resolution_angstrom: float = FIT_LOW_RESOLUTION_ANGSTROM
    fit_high_resolution_angstrom: float | None = None
    randomise_at_fsc: float = RANDOMISE_AT_FSC
    seed: int = 0
    local_resolution: bool = False
    locres_method: str = "band"
    locres_smoothing_wavelengths: float = SMOOTHING_WAVELENGTHS
    locres_sampling_angstrom: float = SAMPLING_ANGSTROM
    locres_radius_angstrom: float | None = None
    locres_edge_angstrom: float | None = None
    detector_pixel_angstrom: float | None = None
    force_mask: bool = False


@dataclass(frozen=True)
class PostprocessResult:
    """What :func:`postprocess` delivers: the FSCs, the resolution (Å: where the FSC that
    ``relion_postprocess`` takes, ``fsc_used``, crosses 0.143, interpolated between shells:
    the phase-randomisation-corrected masked FSC, or the unmasked one where that stays above
    0.143 to a later shell and ``force_mask`` is off, as RELION;
    :func:`~cryoalign.validate.mask_correction.relion_fsc_choice`), the sharpened map, the
    local resolution (``None`` unless asked) and the summary written to
    ``postprocess.json`` (both figures, and RELION's own shell-rounded ``rlnFinalResolution``)."""

    fscs: MaskedFSC
    resolution_angstrom: float
    fsc_used: str
    sharpened: Sharpened
    local: LocalResolution | None
    summary: dict = field(default_factory=dict)


def _checked_inputs(half1: PathLike, half2: PathLike, mask_path: PathLike, angpix: float | None):
    a, b, pixel = read_map_pair(half1, half2, angpix)
    if a.ndim != 3 or len(set(a.shape)) != 1 or a.shape[0] % 2:
        raise InputError(f"{half1}: shape {a.shape}: expected a cubic map of an even box")
    mask = read_solvent_mask(mask_path, a.shape[0], f"{Path(half1).name}'s", pixel)
    if np.allclose(a, b):
        raise InputError(f"{half2}: equal to {half1}: expected two independently refined half maps")
    return a, b, mask, pixel


def postprocess(half1: PathLike, half2: PathLike, mask_path: PathLike, out: PathLike | None = None,
                config: PostprocessConfig = PostprocessConfig(),
                mtf: PathLike | None = None, angpix: float | None = None,
                progress: Callable[[int], None] | None = None) -> PostprocessResult:
    """Post-process the unfiltered, unmasked half maps ``half1``/``half2`` under the mask
    ``mask_path`` (values in [0, 1]); write ``out`` (module docstring) unless ``None``.

    ``mtf``: the detector's MTF table (RELION's STAR, :func:`cryoalign.io.mtf.read_mtf`, in
    1/pixel of ``config.detector_pixel_angstrom``, default the maps' pixel);
    ``angpix`` overrides the maps' voxel size; ``progress`` counts local-resolution steps
    (frequencies, or points with the windowed method)."""
    if config.locres_method not in METHODS:
        raise InputError(f"locres_method {config.locres_method!r}: expected one of {', '.join(METHODS)}")
    a, b, mask, pixel = _checked_inputs(half1, half2, mask_path, angpix)
    mtf_table = None if mtf is None else read_mtf(mtf, config.detector_pixel_angstrom or pixel)
    rng = np.random.default_rng(config.seed)
    fscs = mask_corrected_fsc(a, b, mask, pixel, rng, config.randomise_at_fsc)
    corrected = fscs.corrected.resolution_angstrom(0.143)
    unmasked = fscs.unmasked.resolution_angstrom(0.143)
    fsc_used = relion_fsc_choice(fscs, config.force_mask)
    curve = fscs.corrected if fsc_used == "corrected" else fscs.unmasked
    if fsc_used == "unmasked":
        log.warning("the unmasked FSC reaches further (%.2f Å) than the corrected masked one "
                    "(%.2f Å): the mask cuts density; the unmasked FSC is used, as relion_postprocess "
                    "does (--force-mask keeps the corrected one)", unmasked, corrected)
    resolution = curve.resolution_angstrom(0.143)
    if not np.isfinite(resolution):
        raise InputError(f"{half1}, {half2}: the half maps' FSC is below 0.143 from the first "
                         "shell: no resolution to sharpen to (are they half maps of one structure?)")
    average = 0.5 * (a + b)
    try:
        sharpened = sharpen(average, curve.values, pixel, resolution, config.bfactor,
                            config.fit_low_resolution_angstrom, config.fit_high_resolution_angstrom,
                            mtf_table)
        bfactor_note = None
    except ValueError as err:          # too few shells in the fit range: FSC-weighted, not sharpened
        bfactor_note = f"{err}; B = 0 used (give --bfactor, or --fit-low below the resolution)"
        log.warning("B-factor not fitted: %s", bfactor_note)
        sharpened = sharpen(average, curve.values, pixel, resolution, 0.0, mtf=mtf_table)
    local = None
    if config.local_resolution and config.locres_method == "band":
        local = band_local_resolution(a, b, pixel, mask, resolution,
                                      smoothing_wavelengths=config.locres_smoothing_wavelengths,
                                      progress=progress)
    elif config.local_resolution:
        local = local_resolution(a, b, pixel, np.random.default_rng(config.seed + 1), mask,
                                 config.locres_sampling_angstrom, config.locres_radius_angstrom,
                                 config.locres_edge_angstrom, progress=progress)
    summary = _summary(fscs, resolution, fsc_used, sharpened, local, mask, pixel, config,
                       {"half1": half1, "half2": half2, "mask": mask_path,
                        **({"mtf": mtf} if mtf is not None else {})})
    summary["bfactor_note"] = bfactor_note
    result = PostprocessResult(fscs, resolution, fsc_used, sharpened, local, summary)
    if out is not None:
        write_outputs(Path(out), result, mask, pixel)
    return result


def _summary(fscs: MaskedFSC, resolution: float, fsc_used: str, sharpened: Sharpened,
             local: LocalResolution | None, mask: np.ndarray, pixel: float, config: PostprocessConfig,
             inputs: dict) -> dict:
    shell = fscs.randomised_from_shell
    d = mask.shape[0]
    identities = {k: file_identity(v) for k, v in inputs.items()}
    summary = {
        "resolution_angstrom": resolution,
        "fsc_used": fsc_used,
        "relion_final_resolution_angstrom": relion_final_resolution(
            fscs.corrected if fsc_used == "corrected" else fscs.unmasked, d),
        "bfactor": sharpened.bfactor,
        "bfactor_fitted": sharpened.fit is not None,
        "corrected_resolution_angstrom": fscs.corrected.resolution_angstrom(0.143),
        "unmasked_resolution_angstrom": fscs.unmasked.resolution_angstrom(0.143),
        "masked_resolution_angstrom": fscs.masked.resolution_angstrom(0.143),
        "randomised_from_angstrom": d * pixel / shell if shell else None,
        "mask_sha256": identities["mask"]["sha256"],
        "mask_volume_fraction": float(mask.mean()),
        "pixel_size_angstrom": pixel,
        "box_size": d,
        "guinier_fit": asdict(sharpened.fit) if sharpened.fit else None,
        "seed": config.seed,
        "config": asdict(config),
        "inputs": identities,
        "cryoalign_version": __version__,
    }
    if local is not None:
        inside = local.volume[(mask > 0.5) & (local.volume > 0)]
        summary["local_resolution"] = {
            "median_angstrom": float(np.median(inside)) if inside.size else None,
            "percentiles_5_25_75_95_angstrom": (np.percentile(inside, [5, 25, 75, 95]).tolist()
                                                if inside.size else None),
            "method": local.method, "description": local.description, **local.settings}
    return summary


def write_outputs(out: Path, result: PostprocessResult, mask: np.ndarray, pixel: float) -> None:
    """Every file of the module docstring's layout (each written atomically), the report last."""
    from cryoalign.io.postprocess_star import write_postprocess_star
    from cryoalign.plotting.maps import central_slices_png
    from cryoalign.plotting.postprocess import save_postprocess_figures
    from cryoalign.report.html import write_report
    out.mkdir(parents=True, exist_ok=True)
    sharpened = result.sharpened
    write_map(out / "postprocess.mrc", sharpened.volume, pixel)
    write_map(out / "postprocess_masked.mrc", sharpened.volume * mask, pixel)
    write_fsc_csv(out / "fsc.csv", result.fscs.curves())
    write_columns_csv(out / "guinier.csv", {
        "shell": np.arange(len(sharpened.s2_per_angstrom2)),
        "s2_per_angstrom2": sharpened.s2_per_angstrom2,
        "ln_amplitude_original": sharpened.guinier_original,
        "ln_amplitude_weighted": sharpened.guinier_weighted,
        "ln_amplitude_sharpened": sharpened.guinier_sharpened})
    if result.local is not None:
        write_map(out / "local_resolution.mrc", result.local.volume, pixel)
    write_postprocess_star(out / "postprocess.star", result.summary, result.fscs.curves(), sharpened)
    save_postprocess_figures(out, result.fscs.curves(), sharpened, result.local, mask)
    central_slices_png(sharpened.volume * mask, out / "central_slices.png",
                       f"sharpened, masked: B {sharpened.bfactor:.0f} Å², {result.resolution_angstrom:.2f} Å")
    write_json(out / RESULT_FILE, result.summary)
    write_report(out, kind="postprocess")

