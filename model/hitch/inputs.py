"""What a model reads from a run, prepared once, and the step kernels of a swarm's dynamics.

:class:`RunInputs` is a run as a model sees it (its design columns and F_zh, affine in K2);
:class:`StepKernel` holds the step responses of a swarm's output dynamics with their spectrum.
Both are made by :class:`model.hitch.base.HitchModel` and read by its evaluation and by
:mod:`model.simulate`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.fft

__all__ = ["RunInputs", "StepKernel"]


@dataclass(frozen=True, eq=False)
class RunInputs:
    """What a model reads from one run, precomputed once for many swarm evaluations.

    The design matrix is affine in K2: ``design(K2) = design0 + K2 * design_k2``.

    Attributes
    ----------
    name
        The run's name, for messages.
    n_samples
        Samples in the run.
    dt_s
        Sample interval (s), used by response lags.
    design0
        ``(n_samples, n_linear)``: the design with measured F_zh, or with K2 = 0 for the
        load-transfer F_zh.
    design_k2
        ``(n_samples, n_linear)`` derivative of the design by K2 (load-transfer only), else ``None``.
    hitch_fz_N
        F_zh the model uses: measured, or the load-transfer F_zh at the vehicle's own K2.
    metadata
        ``fz_source``; for the load-transfer F_zh also ``semitrailer_mass_kg``, ``a_x2_source``
        (``"trailer_accel"`` or ``"accel"``) and ``static_hitch_fz_N``.
    signals, fz_terms
        For models with static nonlinear parameters (whose columns depend on them, so
        ``design0`` is not defined and holds NaN): the role signals, and F_zh as
        ``(fz0, dfz_dk2)`` (F_zh = fz0 + K2 dfz_dk2; ``(hitch_fz_N, None)`` when measured).
    """

    name: str
    n_samples: int
    dt_s: float
    design0: np.ndarray
    design_k2: np.ndarray | None
    hitch_fz_N: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    _spectra: dict[int, tuple[np.ndarray, np.ndarray | None]] = field(
        default_factory=dict, repr=False)
    signals: Mapping[str, np.ndarray] | None = field(default=None, repr=False)
    fz_terms: tuple[np.ndarray, np.ndarray | None] | None = field(default=None, repr=False)

    def windowed(self, mask: np.ndarray | slice) -> RunInputs:
        """The inputs restricted to the samples of ``mask`` (boolean or slice), for models without
        dynamics only (a lag needs the whole history; :meth:`HitchModel.predict_inputs` refuses
        these)."""
        design0 = self.design0[mask]
        return dataclasses.replace(
            self, n_samples=int(design0.shape[0]), design0=design0,
            design_k2=None if self.design_k2 is None else self.design_k2[mask],
            hitch_fz_N=self.hitch_fz_N[mask], metadata={**self.metadata, "windowed": True},
            _spectra={},
        )

    def delta_spectra(self, nfft: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Real FFTs (length ``nfft``) of the sample-to-sample increments of the design columns,
        ``(n_linear, nfft // 2 + 1)`` each for ``design0`` and ``design_k2``; cached per ``nfft``.

        A lag's output is ``row 0 + increments * step kernel``; the increments do not depend
        on the particle, so their spectra are computed once per run.
        """
        cached = self._spectra.get(nfft)
        if cached is None:
            def spec(X):
                dX = np.diff(X, axis=0, prepend=X[:1])
                return np.ascontiguousarray(scipy.fft.rfft(dX, nfft, axis=0).T)
            cached = (spec(self.design0),
                      None if self.design_k2 is None else spec(self.design_k2))
            self._spectra[nfft] = cached
        return cached


class StepKernel:
    """Step kernels ``(P, n_max)`` of a swarm's output dynamics (see :func:`apply_response`).

    For the lag, the first-order-hold kernel :func:`second_order_foh_kernel`. One kernel serves
    every run of its sample interval that is at most ``n_max`` long: the FFT length
    ``nfft >= 2 n_max - 1`` keeps the linear convolution free of wrap-around, and the kernel's
    spectrum is computed once.
    """

    def __init__(self, step_response: np.ndarray) -> None:
        self.step = np.atleast_2d(np.asarray(step_response, dtype=np.float64))
        self.n_max = int(self.step.shape[1])
        self.nfft = scipy.fft.next_fast_len(2 * self.n_max - 1, real=True)
        self._spectrum: np.ndarray | None = None
        self.identity = np.all(self.step == 1.0, axis=1)
        """``(P,)``: the particles whose dynamics are none (kernel exactly 1, e.g. a lag of zero
        delay). Their output is the static prediction itself, not its FFT round trip, so such a
        particle reproduces the static model to the last bit."""

    @property
    def spectrum(self) -> np.ndarray:
        """``(P, nfft // 2 + 1)`` real FFT of the step kernels."""
        if self._spectrum is None:
            self._spectrum = scipy.fft.rfft(self.step, self.nfft, axis=1)
        return self._spectrum
