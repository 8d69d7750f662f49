"""Expert policy checkpoints shipped with the package (and written by ``recipes/train_expert.py``).

A checkpoint is two files in one directory: ``<task>.pt`` (the actor's ``state_dict``, loaded
with ``weights_only=True``) and ``<task>.json`` (its card: settings, evaluated return, command).
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
from torchrl.data import Bounded

from torchrl_vfo.checkpoint import save_checkpoint, write_json
from torchrl_vfo.envs.gym import task_spec
from torchrl_vfo.modules import make_tanh_normal_actor

EXPERTS_DIR = Path(__file__).parent / "experts"


def save_expert(directory: str | Path, actor, card: dict) -> Path:
    """Writes ``<task>.pt`` and ``<task>.json`` atomically; returns the checkpoint path."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    task = card["task"]
    ckpt = directory / f"{task}.pt"
    # a card that cannot be written (NaN, not JSON) is refused before the weights are replaced
    json.dumps(card, allow_nan=False)
    save_checkpoint(ckpt, actor.state_dict())
    write_json(directory / f"{task}.json", card)
    return ckpt


def _expert_dir(directory) -> Path:
    return Path(directory) if directory is not None else EXPERTS_DIR


def load_expert_card(task: str, directory: str | Path | None = None) -> dict:
    """The card of an expert (without loading its weights); errors name the missing/corrupt file."""
    directory = _expert_dir(directory)
    for path in (directory / f"{task}.pt", directory / f"{task}.json"):
        if not path.exists():
            raise FileNotFoundError(
                f"No expert for {task!r}: {path} is missing. Train one with "
                f"`python recipes/train_expert.py env.task={task} output.export_to={directory}`."
            )
    card_path = directory / f"{task}.json"
    try:
        return json.loads(card_path.read_text())
    except json.JSONDecodeError as err:
        raise RuntimeError(f"Expert card {card_path} is corrupt: {err}") from err


def load_expert(task: str, directory: str | Path | None = None):
    """Loads an expert actor and its card.

    Args:
        task (str): task name, e.g. ``"HalfCheetah-v5"``.
        directory (path, optional): where ``<task>.pt``/``<task>.json`` live. Defaults to the
            experts shipped with the package.

    Returns:
        ``(actor, card)``.

    Examples:
        >>> from torchrl_vfo.data import load_expert
        >>> actor, card = load_expert("HalfCheetah-v5")
        >>> card["task"]
        'HalfCheetah-v5'
    """
    card = load_expert_card(task, directory)
    ckpt = _expert_dir(directory) / f"{task}.pt"
    spec = task_spec(task)
    action_spec = Bounded(-torch.ones(spec.action_dim), torch.ones(spec.action_dim), (spec.action_dim,))
    actor = make_tanh_normal_actor(spec.obs_dim, action_spec, card["num_cells"])
    try:
        state = torch.load(ckpt, weights_only=True)
        actor.load_state_dict(state)
    except Exception as err:  # noqa: BLE001 - any failure here means an unusable checkpoint
        raise RuntimeError(f"Expert checkpoint {ckpt} is corrupt or incompatible: {err}") from err
    actor.eval()
    return actor, card
