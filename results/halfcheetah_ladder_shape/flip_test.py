"""The flip test shared by this study's scripts: an episode is *flipped* when the root's pitch
(``observation[1]``) exceeds pi/2 in magnitude for more than half of its steps."""
import numpy as np


def flipped(data, episodes: int) -> np.ndarray:
    """One bool per episode ``0 .. episodes - 1`` of ``data`` (entries ``episode``, ``observation``)."""
    ep, pitch = data["episode"].numpy(), data["observation"][:, 1].numpy()
    return np.array([(np.abs(pitch[ep == e]) > np.pi / 2).mean() > 0.5 for e in range(episodes)])


def flip_summary(returns, flips: np.ndarray) -> dict:
    """The flip count and the mean returns of flipped and upright episodes (``None`` when empty)."""
    returns = np.asarray(returns)
    return {"flipped": int(flips.sum()),
            "return_flipped": float(returns[flips].mean()) if flips.any() else None,
            "return_upright": float(returns[~flips].mean()) if (~flips).any() else None}
