"""Small frozen dataclasses that carry particle metadata between layers.

Every per-particle field is a numpy array with leading dimension ``N``. Units are in the
field names. Poses follow the one convention of :mod:`cryoalign.geometry.rotations`:
RELION ZYZ Euler angles in degrees, whose matrix ``A`` takes map coordinates to particle
coordinates (``r_particle = A @ r_map``). Origins follow RELION's ``rlnOriginX/Y/ZAngst``:
the particle is the projection translated by **minus** the origin.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from cryoalign.errors import InputError


@dataclass(frozen=True)
class CTFParams:
    """RELION CTF parameters, one entry per particle (arrays of shape ``(N,)``).

    Defocus is positive for underfocus. ``defocus_angle_deg`` is the angle between the x
    axis and the defocus-U direction. ``bfactor_angstrom2`` is RELION's ``rlnCtfBfactor``
    (the CTF is multiplied by ``exp(-B k^2 / 4)``).
    """

    defocus_u_angstrom: np.ndarray
    defocus_v_angstrom: np.ndarray
    defocus_angle_deg: np.ndarray
    voltage_kv: np.ndarray
    cs_mm: np.ndarray
    amplitude_contrast: np.ndarray
    phase_shift_deg: np.ndarray
    bfactor_angstrom2: np.ndarray
    scale: np.ndarray

    def __len__(self) -> int:
        return len(self.defocus_u_angstrom)

    def take(self, index) -> "CTFParams":
        """The CTFs of the particles selected by ``index`` (slice, mask or integer array)."""
        return CTFParams(**{k: np.asarray(v)[index] for k, v in self.__dict__.items()})

    @staticmethod
    def constant(n: int, *, defocus_u_angstrom: float = 15000.0,
                 defocus_v_angstrom: float | None = None, defocus_angle_deg: float = 0.0,
                 voltage_kv: float = 300.0, cs_mm: float = 2.7,
                 amplitude_contrast: float = 0.1, phase_shift_deg: float = 0.0,
                 bfactor_angstrom2: float = 0.0, scale: float = 1.0) -> "CTFParams":
        """``n`` identical CTFs (defocus V defaults to defocus U: no astigmatism)."""
        v = defocus_u_angstrom if defocus_v_angstrom is None else defocus_v_angstrom
        values = dict(defocus_u_angstrom=defocus_u_angstrom, defocus_v_angstrom=v,
                      defocus_angle_deg=defocus_angle_deg, voltage_kv=voltage_kv, cs_mm=cs_mm,
                      amplitude_contrast=amplitude_contrast, phase_shift_deg=phase_shift_deg,
                      bfactor_angstrom2=bfactor_angstrom2, scale=scale)
        return CTFParams(**{k: np.full(n, float(x)) for k, x in values.items()})


@dataclass(frozen=True)
class TiltGeometry:
    """A tomogram's tilt series: tilt range (degrees) and tilt axis, for the missing wedge.

    The tilt axis lies in the x-y plane at ``axis_angle_deg`` from the y axis (0: about y).
    A tilt by +theta about y rotates the specimen so that the measured central plane has
    normal ``(sin theta, 0, cos theta)`` in the tomogram frame. ``step_deg`` > 0 samples
    the tilts discretely (used for a tilt-sampled 3D CTF); 0 means a continuous wedge.
    """

    min_tilt_deg: float = -60.0
    max_tilt_deg: float = 60.0
    axis_angle_deg: float = 0.0
    step_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (-90.0 <= self.min_tilt_deg < self.max_tilt_deg <= 90.0):
            raise InputError(
                f"tilt range [{self.min_tilt_deg}, {self.max_tilt_deg}] deg: expected "
                "-90 <= min_tilt < max_tilt <= 90")
        if self.step_deg < 0:
            raise InputError(f"tilt step {self.step_deg} deg: expected >= 0")

    def tilt_angles_deg(self) -> np.ndarray:
        """The sampled tilt angles (degrees); a single 0 entry for a continuous wedge."""
        if self.step_deg == 0:
            return np.zeros(1)
        n = int(np.floor((self.max_tilt_deg - self.min_tilt_deg) / self.step_deg + 1e-9)) + 1
        return self.min_tilt_deg + self.step_deg * np.arange(n)


@dataclass(frozen=True)
class ParticleSet:
    """Metadata of N particles (2D images or 3D subtomograms), as in a RELION STAR file.

    ``image_names`` are RELION ``rlnImageName`` strings (``000001@stack.mrcs`` or a plain
    path), relative to the folder ``root`` (:func:`cryoalign.io.relion.names_root`: the STAR
    file's or, for a RELION project, the project's). ``origins_angstrom`` is
    ``(N, 2)`` for images and ``(N, 3)`` for subtomograms, in RELION's sign convention.
    ``extra`` holds any other particle columns, read or to be written, unchanged.

    ``ctf_phase_flipped`` / ``ctf_premultiplied`` ``(N,)`` bool: the images were already
    multiplied by sign(CTF) (RELION's ``rlnCtfDataArePhaseFlipped``) or by the CTF (RELION
    4's ``rlnCtfDataAreCtfPremultiplied``), per optics group in the STAR file; ``None``: the
    STAR file does not say (taken as not flipped, not premultiplied, and not written).
    ``optics`` is the STAR file's ``data_optics`` table as read (column name -> one value per
    group, in row order; ``None`` for RELION 3.0 files), which ``optics_group`` (the
    particles' ``rlnOpticsGroup``) indexes; written back group by group.
    """

    image_names: tuple[str, ...]
    euler_deg: np.ndarray
    origins_angstrom: np.ndarray
    ctf: CTFParams
    pixel_size_angstrom: float
    box_size: int
    dimensionality: int = 2
    root: str = "."
    random_subset: np.ndarray | None = None
    ctf_image_names: tuple[str, ...] | None = None
    optics_group: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    ctf_phase_flipped: np.ndarray | None = None
    ctf_premultiplied: np.ndarray | None = None
    optics: dict | None = None

    def __len__(self) -> int:
        return len(self.image_names)

    def take(self, index) -> "ParticleSet":
        """The particles selected by ``index`` (slice, boolean mask or integer array)."""
        idx = np.arange(len(self))[index]

        def pick(x):
            return None if x is None else np.asarray(x)[idx]

        names = None if self.ctf_image_names is None else tuple(pick(self.ctf_image_names))
        return replace(self, image_names=tuple(pick(self.image_names)),
                       euler_deg=pick(self.euler_deg), origins_angstrom=pick(self.origins_angstrom),
                       ctf=self.ctf.take(idx), random_subset=pick(self.random_subset),
                       ctf_image_names=names, optics_group=pick(self.optics_group),
                       extra={k: pick(v) for k, v in self.extra.items()},
                       ctf_phase_flipped=pick(self.ctf_phase_flipped),
                       ctf_premultiplied=pick(self.ctf_premultiplied))

    def with_ctf_flags(self, phase_flipped: bool = False, premultiplied: bool = False,
                       source: str = "particles") -> "ParticleSet":
        """The set with every image declared phase-flipped and/or CTF-premultiplied (the
        user's word for a STAR file that carries no flag, e.g. RELION 3.0's); ``False``
        leaves a flag as it is. Raises :class:`~cryoalign.errors.InputError` naming
        ``source``, the column and the first particle where the STAR file says otherwise."""
        changes: dict[str, object] = {}
        for wanted, name, column in ((phase_flipped, "ctf_phase_flipped", "rlnCtfDataArePhaseFlipped"),
                                     (premultiplied, "ctf_premultiplied", "rlnCtfDataAreCtfPremultiplied")):
            if not wanted:
                continue
            given = getattr(self, name)
            if given is not None and not np.all(given):
                first = int(np.flatnonzero(~np.asarray(given, dtype=bool))[0])
                raise InputError(f"{source}: column {column}: the STAR file says 0 (particle "
                                 f"{first + 1}, {self.image_names[first]!r}), but the images "
                                 f"were declared {name.replace('ctf_', '').replace('_', '-')} "
                                 "on the command line")
            changes[name] = np.ones(len(self), dtype=bool)
        return replace(self, **changes) if changes else self  # type: ignore[arg-type]

    def replace(self, **changes) -> "ParticleSet":
        """A copy with the given fields changed."""
        return replace(self, **changes)


@dataclass(frozen=True)
class WeightedPoses:
    """``M`` candidate poses per particle with weights summing to 1: rotations
    ``(N, M, 3, 3)``, RELION origins ``(N, M, ndim)`` in pixels (2 for images, 3 for
    subtomograms), weights ``(N, M)``."""

    rotations: np.ndarray
    origins_px: np.ndarray
    weights: np.ndarray


@dataclass(frozen=True)
class FSCCurve:
    """FSC per shell: ``values[i]`` at ``frequency_per_angstrom[i]`` (shell ``i``)."""

    values: np.ndarray
    frequency_per_angstrom: np.ndarray
    pixel_size_angstrom: float

    def resolution_angstrom(self, threshold: float) -> float:
        """Resolution (Å) where the FSC first drops below ``threshold`` (linear interpolation
        between shells; Nyquist if it never does; ``inf`` if already below at shell 1)."""
        v, f = self.values, self.frequency_per_angstrom
        below = np.nonzero(v[1:] < threshold)[0]
        if below.size == 0:
            return 1.0 / f[-1]
        i = below[0] + 1                          # first shell below, i >= 1
        if i == 1:
            return float("inf")
        t = (v[i - 1] - threshold) / (v[i - 1] - v[i])
        return float(1.0 / (f[i - 1] + t * (f[i] - f[i - 1])))
