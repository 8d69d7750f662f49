"""Seeds derived from a run's seed, one per purpose, that never repeat the run's own stream.

A run seeded ``s`` draws its initial weights from ``torch.manual_seed(s)``. A second generator
seeded ``s`` too (for batch indices, environment resets, policy samples) would replay those very
numbers; :func:`derived_seed` gives each purpose its own seed instead, from NumPy's
``SeedSequence`` of the run's seed and a purpose index.
"""
from __future__ import annotations

import numpy as np


def derived_seed(seed: int, *purpose: int) -> int:
    """A 32-bit seed for ``purpose`` (one or more non-negative ints) of the run seeded ``seed``:
    ``SeedSequence([seed, *purpose])``'s first word. Different purposes give unrelated seeds.

    Examples:
        >>> from torchrl_vfo.seeding import derived_seed
        >>> derived_seed(0, 0) == derived_seed(0, 0) != derived_seed(0, 1)
        True
        >>> derived_seed(3, 0) != 3
        True
    """
    if not purpose:
        raise ValueError("derived_seed needs a purpose index besides the seed.")
    return int(np.random.SeedSequence([int(seed), *(int(p) for p in purpose)]).generate_state(1)[0])
