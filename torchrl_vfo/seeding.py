"""Seeds derived from a run's seed, one per purpose, that never repeat the run's own stream.

A run seeded ``s`` draws its initial weights from ``torch.manual_seed(s)``. A second generator
seeded ``s`` too (for batch indices, environment resets, policy samples) would replay those very
numbers; :func:`derived_seed` gives each purpose its own seed instead, from NumPy's
``SeedSequence`` of the run's seed and a purpose index.

The indices in use: an offline run's batch indices 0
(:func:`~torchrl_vfo.trainers.stacked.batch_stream_seed`), a stacked SQIL run's policy samples 1
(``recipes/benchmark.py``). A SAC expert's collection chunks use the chunk index itself
(:func:`~torchrl_vfo.trainers.expert.chunk_seed`): a separate program, whose seeds may
coincide with those; a new purpose within one program takes an index of its own (or a second
index, ``derived_seed(seed, purpose, k)``).
"""
from __future__ import annotations

import numpy as np


def derived_seed(seed: int, *purpose: int) -> int:
    """A 32-bit seed for ``purpose`` (one or more non-negative ints) of the run seeded ``seed``:
    ``SeedSequence([seed, *purpose])``'s first word. Different purpose indices give unrelated seeds.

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
