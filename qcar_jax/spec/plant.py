"""The simulated rig's plant settings (no JAX): a sweep's (and ``qcar tune``'s) ``plant:`` section.

:class:`PlantSpec` is the frozen value; :func:`qcar_jax.sweep.signals_np.plant_params` /
``rig_matrices`` turn it into the quarter-car parameters and the rig's discrete model (the one
place that does). Its defaults are the ``plant:`` section's (:data:`qcar_jax.sweep.config.PLANT`
reads them from here).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

__all__ = ["PARAMETERS", "PlantSpec"]

PARAMETERS = ("m_s", "m_u", "k_s", "k_u", "c_s")  # the quarter car's physical parameters (SI)


@dataclasses.dataclass(frozen=True)
class PlantSpec:
    """The linear quarter car the sweep simulates, and its rig effects.

    Attributes:
      preset: ``"thesis"`` (the thesis rig's parameters, overridden by those given), or None
        (then every parameter is given).
      m_s, m_u: sprung / unsprung mass [kg]; k_s, k_u: suspension / tyre stiffness [N/m];
        c_s: damping [N s/m] — each None: the preset's.
      zeta: damping ratio ``c_s / (2 √(k_s m_s))`` instead of ``c_s`` (or None).
      method: discretisation of the rig model, ``"tustin"`` | ``"zoh"``.
      input_delay_samples: pure delay before the plant [samples] (``qcar rig`` reads the
        sensors, then writes the command: the plant acts one sample late).
      effects: the rig-like plant's effects (every :class:`qcar_jax.sim.effects.RigEffects`
        field resolved, with its ``preset``), or None: the linear plant.
    """

    preset: str | None = "thesis"
    m_s: float | None = None
    m_u: float | None = None
    k_s: float | None = None
    k_u: float | None = None
    c_s: float | None = None
    zeta: float | None = None
    method: str = "tustin"
    input_delay_samples: int = 1
    effects: Mapping | None = None

    @classmethod
    def from_mapping(cls, spec: Mapping) -> PlantSpec:
        """From a validated ``plant`` section (``effects`` absent: the linear plant)."""
        return cls(**{f.name: spec.get(f.name, f.default) for f in dataclasses.fields(cls)})

    def overrides(self) -> dict[str, float]:
        """The physical parameters given (SI), ``zeta`` not resolved."""
        return {k: float(getattr(self, k)) for k in PARAMETERS if getattr(self, k) is not None}
