"""MBPO's resume state: what a run continued from its checkpoint needs to be the same run.

The run directory's ``agent.zip`` holds, besides SB3's entries, the real replay buffer, the
model pool and the state of every random generator (``resume_*`` entries); an agent loaded
from it continues the run bit for bit (see :meth:`MBPO.learn`).
"""

from __future__ import annotations

import io
import json
import pathlib
import pickle
import random
import zipfile
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer

from torchrl_mbrl._common.plain import from_plain, to_plain

__all__ = ["RESUME_ENTRIES", "ResumeStateMixin"]

RESUME_ENTRY = "resume_state.json"
RESUME_ARRAYS_ENTRY = "resume_arrays.npz"
RESUME_POOL_ENTRY = "resume_model_pool.pt"  # not .pth: SB3's loader reads those as params
RESUME_OBJECTS_ENTRY = "resume_objects.pkl"


def _buffer_state(rb: ReplayBuffer, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """The filled part of an SB3 replay buffer (any subclass: its array attributes whose first
    axis is the buffer's, other arrays whole, plain scalars), arrays into ``arrays``."""
    upper = rb.buffer_size if rb.full else rb.pos
    scalars: dict[str, Any] = {}
    for name, value in vars(rb).items():
        items = value.items() if isinstance(value, dict) else [(None, value)]
        for key, arr in items:
            if isinstance(arr, np.ndarray):
                cut = arr.ndim > 0 and arr.shape[0] == rb.buffer_size
                entry = f"rb/{name}" if key is None else f"rb/{name}/{key}"
                arrays[entry] = arr[:upper] if cut else arr
                scalars.setdefault("_arrays", []).append([name, key, cut])
        if isinstance(value, (bool, int, float)) and not isinstance(value, np.generic):
            scalars[name] = value
    return scalars


def _load_buffer_state(rb: ReplayBuffer, state: dict[str, Any], arrays: dict[str, Any]) -> None:
    for name, key, cut in state.get("_arrays", []):
        saved = arrays[f"rb/{name}" if key is None else f"rb/{name}/{key}"]
        target = getattr(rb, name) if key is None else getattr(rb, name)[key]
        if cut:
            target[: len(saved)] = saved
        else:
            target[...] = saved
    for name, value in state.items():
        if name != "_arrays":
            setattr(rb, name, value)

#: The zip entries of the resume state.
RESUME_ENTRIES = (RESUME_ENTRY, RESUME_ARRAYS_ENTRY, RESUME_POOL_ENTRY, RESUME_OBJECTS_ENTRY)


class ResumeStateMixin:
    """
    Writes and reads the resume state of :class:`~sb3_mbrl.MBPO` (``save(...,
    resume_state=True)``, and :meth:`MBPO.load` when the zip has it).
    """

    def _generators(self) -> dict[str, th.Generator]:
        """MBPO's torch generators by name (those the dynamics/termination models have)."""
        gens = {"rollout": self._rollout_generator, "lenses": self._lens_generator}
        for name, owner in (
            ("dynamics_sample", self.dynamics_model),
            ("dynamics_trainer", getattr(self.dynamics_model, "trainer", None)),
            ("termination", self.termination_model),
        ):
            gen = getattr(owner, "generator", None)
            if isinstance(gen, th.Generator):
                gens[name] = gen
        return gens

    def _write_resume_state(self, archive: zipfile.ZipFile) -> None:
        arrays: dict[str, np.ndarray] = {}
        np_state = np.random.get_state()  # noqa: NPY002 (SB3 samples its buffers with it)
        arrays["rng/numpy_global"] = np_state[1]  # type: ignore[index]
        arrays["rng/torch_global"] = th.get_rng_state().numpy()
        for name, gen in self._generators().items():
            arrays[f"rng/{name}"] = gen.get_state().numpy()
        buffer: dict[str, Any] = {}
        if self.replay_buffer is not None:
            buffer = _buffer_state(self.replay_buffer, arrays)
        state = {
            "format": 1,
            # the env has just started an episode from a seeded reset that load repeats
            "exact": bool(self._fresh_episode and self.n_envs == 1),
            "numpy_global": [np_state[0], *to_plain(np_state[2:], leaves="python")],  # type: ignore[index]
            "python_random": to_plain(random.getstate(), leaves="python"),
            "action_space": self.action_space.np_random.bit_generator.state,
            "replay_buffer": buffer,
        }
        archive.writestr(RESUME_ENTRY, json.dumps(state))
        # object arrays (HER's infos: dicts) are pickled, as SB3 pickles its buffers; the
        # rest loads with allow_pickle=False
        objects = {k: arrays.pop(k) for k in list(arrays) if arrays[k].dtype == object}
        if objects:
            archive.writestr(RESUME_OBJECTS_ENTRY, pickle.dumps(objects))
        npz = io.BytesIO()
        np.savez(npz, **arrays)
        archive.writestr(RESUME_ARRAYS_ENTRY, npz.getvalue())
        pool = io.BytesIO()
        th.save(self.model_pool.ring_state(), pool)
        archive.writestr(RESUME_POOL_ENTRY, pool.getvalue())

    def _read_resume_state(self, path: pathlib.Path) -> bool:
        """Restore :meth:`_write_resume_state`'s entries; :return: whether the zip had them"""
        with zipfile.ZipFile(path) as archive:
            if RESUME_ENTRY not in archive.namelist():
                return False
            state = json.loads(archive.read(RESUME_ENTRY).decode())
            with np.load(io.BytesIO(archive.read(RESUME_ARRAYS_ENTRY)), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            if RESUME_OBJECTS_ENTRY in archive.namelist():  # trusted, as SB3's data entry
                arrays.update(pickle.loads(archive.read(RESUME_OBJECTS_ENTRY)))
            pool = th.load(
                io.BytesIO(archive.read(RESUME_POOL_ENTRY)), map_location="cpu", weights_only=True
            )
        if self.replay_buffer is not None and state["replay_buffer"]:
            _load_buffer_state(self.replay_buffer, state["replay_buffer"], arrays)
        self.model_pool.load_ring_state(pool)
        for name, gen in self._generators().items():
            if f"rng/{name}" in arrays:
                gen.set_state(th.from_numpy(arrays[f"rng/{name}"].copy()))
        self.action_space.np_random.bit_generator.state = state["action_space"]
        # the env's episode: start it from the reset that the saved run made (exact), or
        # from the next seed of the stream (the interrupted episode restarts)
        if self.env is not None:
            exact = bool(state["exact"])
            self._restart_episode(self._checkpoints - 1 if exact else self._checkpoints)
            if not exact:
                self._checkpoints += 1
        # global generators last: building the agent above drew from them
        kind, *rest = state["numpy_global"]
        np.random.set_state((kind, arrays["rng/numpy_global"], *rest))  # noqa: NPY002
        th.set_rng_state(th.from_numpy(arrays["rng/torch_global"].copy()))
        random.setstate(from_plain(state["python_random"], sequences="tuple"))
        self._resumed = True
        return True
