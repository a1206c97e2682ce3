"""Census of a population: how often the sampler rejected impossible anatomy, and the
variation of the subjects it kept (``ultrahit population --census``)."""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from .params import PARAM_SPECS
from .subject import Population, Subject


@dataclass
class Census:
    """Sampling statistics and the subjects of one population."""

    subjects: list[Subject]
    draws: int  # complete subjects drawn, kept ones included
    tortuosity_redraws: int
    reasons: Counter = field(default_factory=Counter)  # why rejected draws were rejected

    @property
    def rejected(self) -> int:
        return self.draws - len(self.subjects)

    @property
    def rejected_fraction(self) -> float:
        return self.rejected / self.draws

    def variation(self) -> list[tuple[str, str, float, float, float, float]]:
        """(parameter, unit, mean, sd, min, max) over the kept subjects."""
        rows = []
        for s in PARAM_SPECS:
            v = np.array([getattr(sub.params, s.name) for sub in self.subjects], dtype=np.float64)
            rows.append((s.name, s.unit, float(v.mean()), float(v.std(ddof=1)), float(v.min()), float(v.max())))
        return rows

    def categorical(self) -> dict[str, Counter]:
        return {k: Counter(getattr(s.params, k) for s in self.subjects)
                for k in ("sex", "ica_tortuosity", "ica_takeoff_variant")}


def take_census(pop: Population) -> Census:
    """Draw every subject of ``pop`` again, recording what the sampler rejected (~0.1-0.5 s
    per subject)."""
    subs, draws, redraws, reasons = [], 0, 0, Counter()
    for i, sid in enumerate(pop.ids()):
        sub, st = Subject.sample_with_stats(pop.subject_seed(i), subject_id=sid)
        subs.append(sub)
        draws += st.draws
        redraws += st.tortuosity_redraws
        reasons.update(st.reasons)
    return Census(subs, draws, redraws, reasons)


def format_census(c: Census) -> str:
    """The census as a plain-text report (rejections, categorical shares, variation table)."""
    n = len(c.subjects)
    lines = [f"{n} subjects kept from {c.draws} drawn: {c.rejected} rejected "
             f"({c.rejected_fraction:.1%} of draws); {c.tortuosity_redraws} kink/coil re-aims"]
    for reason, k in c.reasons.most_common():
        lines.append(f"  {k:5d}  {reason}")
    for k, cnt in c.categorical().items():
        lines.append(f"{k}: " + ", ".join(f"{v} {m / n:.0%}" for v, m in sorted(cnt.items())))
    lines.append(f"\n{'parameter':26s} {'unit':5s} {'mean':>8s} {'sd':>7s} {'min':>8s} {'max':>8s}")
    for name, unit, m, sd, lo, hi in c.variation():
        lines.append(f"{name:26s} {unit:5s} {m:8.2f} {sd:7.2f} {lo:8.2f} {hi:8.2f}")
    return "\n".join(lines)
