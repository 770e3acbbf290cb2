"""MBPO on disk: SB3's ``save``/``load`` contract plus the dynamics model, the model pool and
checked, atomic files.

An MBPO zip is an SB3 zip (``data``, ``policy.pth``, ``pytorch_variables.pth``, the optimisers'
``.pth`` entries) with ``dynamics_model.pth`` (and its optimiser's), the plain-data
``dynamics_model_config.json`` that :meth:`MBPO.load_dynamics_model` rebuilds the model from
without unpickling, and, in a run directory's checkpoint, the resume state
(:mod:`sb3_mbrl.mbpo.resume`). The config is the ``_config_dict`` value of ``data``.
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import pickle
import zipfile
import zlib
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

import torch as th
from stable_baselines3.common.type_aliases import GymEnv

from sb3_mbrl.mbpo.config import MBPOConfig
from sb3_mbrl.mbpo.envs import make_env_for
from sb3_mbrl.mbpo.schedule import check_schedule
from torchrl_mbrl._common.plain import from_plain, to_plain
from torchrl_mbrl._common.serialization import (
    CheckpointError,
    atomic_write,
    checkpoint_kind,
    diagnose_zip,
    load_checkpoint,
    save_checkpoint,
)

__all__ = [
    "CONFIG_KEY",
    "DYNAMICS_CONFIG_ENTRY",
    "SB3_ENTRIES",
    "NotAnMBPOFileError",
    "PersistenceMixin",
    "check_agent_zip",
    "existing_zip_path",
    "read_zip_dynamics",
    "with_data_values",
    "zip_plain_data",
]

SelfMBPO = TypeVar("SelfMBPO")

#: The key of the plain-data config in the zip's ``data`` entry.
CONFIG_KEY = "_config_dict"
DYNAMICS_CONFIG_ENTRY = "dynamics_model_config.json"
SB3_ENTRIES = ("data", "policy.pth", "pytorch_variables.pth")

#: Attributes that agents saved before the config object held MBPO's options (copies of its
#: fields; SB3's ``load(**kwargs)`` sets them too): folded into the config on load.
LEGACY_ATTRIBUTES = (
    "rollout_schedule", "epoch_length", "model_train_freq", "rollout_batch_size", "real_ratio",
    "model_retain_epochs", "num_members", "num_elites", "termination_kwargs",
    "model_fit_kwargs", "rollout_disagreement_threshold", "on_nonfinite",
    "small_data_scaling", "model_based", "lenses", "lens_horizon",
)  # fmt: skip


class NotAnMBPOFileError(ValueError, RuntimeError):
    """Parameters without a dynamics model (saved by plain SAC) given to an MBPO agent."""

    # also a RuntimeError: SB3's load() re-raises those unchanged (its ValueError handler
    # would replace the message by a KeyError about DQN's optimizer)


def legacy_values(config: MBPOConfig) -> dict[str, Any]:
    """What the :data:`LEGACY_ATTRIBUTES` held for ``config`` (the schedule as a 4-tuple, the
    elites capped at the members)."""
    sizes = config.model.model_kwargs()
    values = {name: getattr(config, name, None) for name in LEGACY_ATTRIBUTES}
    values.update(
        rollout_schedule=check_schedule(config.rollout_schedule),
        num_members=int(sizes["num_members"]),
        num_elites=int(sizes["num_elites"]),
    )
    return values


def fold_legacy_attributes(config: MBPOConfig, attributes: Mapping[str, Any]) -> MBPOConfig:
    """``config`` with the legacy attributes that differ from it applied (a saved real ratio
    set through the deprecated buffer class, or ``MBPO.load(path, real_ratio=...)``)."""
    current = legacy_values(config)
    changed: dict[str, Any] = {}
    for name, value in attributes.items():
        if name == "rollout_schedule":
            if check_schedule(value) != current[name]:
                changed[name] = tuple(value)
        elif value != current[name]:
            changed[name] = value
    return config.replace(**changed) if changed else config


def with_data_values(zip_bytes: bytes, values: Mapping[str, Any]) -> io.BytesIO:
    """The SB3 zip ``zip_bytes`` with ``values`` added to its JSON ``data`` entry (the same
    entries in the same order; ``data`` as SB3 writes it, ``indent=4``)."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(zip_bytes)) as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            payload = src.read(info)
            if info.filename == "data":
                data = json.loads(payload.decode())
                data.update(values)
                payload = json.dumps(data, indent=4).encode()
            dst.writestr(info, payload)
    return out


def torch_archive_message(path: pathlib.Path) -> str:
    """Why a ``torch.save`` file is not an MBPO zip, naming its loader when it has one."""
    found = checkpoint_kind(path)
    if found is None:
        return (
            f"{str(path)!r} is a PyTorch file, not an MBPO zip written by MBPO.save; "
            "load it with the loader that wrote it."
        )
    kind, loader = found
    name = {"pets": "PETS", "pilco": "PILCO", "mbpo_dynamics": "MBPO dynamics-model"}.get(
        kind, kind
    )
    return f"{str(path)!r} is not an MBPO zip: this is a {name} file, use {loader}."


def check_agent_zip(path: pathlib.Path) -> None:
    """Raise ``CheckpointError`` naming what is wrong with an agent zip, before SB3 reads it
    (from :func:`torchrl_mbrl._common.serialization.diagnose_zip`)."""
    found = diagnose_zip(path)
    size = found.size
    if found.layout == "torch":
        raise CheckpointError(torch_archive_message(path))
    if found.layout in ("none", "embedded"):
        raise CheckpointError(
            f"{str(path)!r} is truncated or corrupt ({size} bytes): its zip directory is "
            "missing, so it is not a readable zip archive."
        )
    unreadable = (zipfile.BadZipFile, zlib.error, EOFError, ValueError)
    try:
        if found.test_error is not None:
            raise found.test_error
        if found.damaged is not None:
            raise CheckpointError(
                f"{str(path)!r} is truncated or corrupt ({size} bytes): zip entry "
                f"{found.damaged!r} fails its CRC check."
            )
        missing = [entry for entry in SB3_ENTRIES if entry not in found.names]
        if not missing and "dynamics_model.pth" not in found.names:
            # plain SAC zips lack it too: those get SB3's load and MBPO's own message
            with zipfile.ZipFile(path) as archive:
                data = json.loads(archive.read("data").decode())
            if CONFIG_KEY in data or "rollout_schedule" in data:
                missing.append("dynamics_model.pth")
    except unreadable as err:
        raise CheckpointError(
            f"{str(path)!r} is truncated or corrupt ({size} bytes; reading the zip: {err})."
        ) from err
    if missing:
        raise CheckpointError(
            f"{str(path)!r} is truncated or corrupt ({size} bytes): zip entry "
            f"{missing[0]!r} missing (an MBPO zip holds {', '.join(SB3_ENTRIES)} and "
            "dynamics_model.pth)."
        )


def existing_zip_path(path: str | os.PathLike[str]) -> pathlib.Path:
    """``path``, or ``path.zip`` when only that exists (as SB3's loader resolves it)."""
    path = pathlib.Path(path)
    if not path.exists() and path.suffix == "":
        with_zip = path.with_name(path.name + ".zip")
        if with_zip.exists():
            return with_zip
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {str(path)!r}")
    return path


def read_zip_dynamics(path: pathlib.Path) -> dict[str, Any]:
    """The dynamics-model config and tensors of an agent zip; never reads its ``data``."""
    check_agent_zip(path)
    state: dict[str, Any] = {}
    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            if DYNAMICS_CONFIG_ENTRY not in names:
                raise CheckpointError(
                    f"{str(path)!r} has no {DYNAMICS_CONFIG_ENTRY!r} entry (saved by plain SAC "
                    "or before it existed); load the agent with MBPO.load (trusted files only) "
                    "and call save_dynamics_model."
                )
            state["config"] = json.loads(archive.read(DYNAMICS_CONFIG_ENTRY).decode())
            for key, entry in (
                ("state_dict", "dynamics_model.pth"),
                ("optimizer", "dynamics_model.trainer.optimizer.pth"),
            ):
                if entry in names:
                    with archive.open(entry) as f:
                        state[key] = th.load(
                            io.BytesIO(f.read()), map_location="cpu", weights_only=True
                        )
            if "state_dict" in state and "pytorch_variables.pth" in names:  # elite indices
                with archive.open("pytorch_variables.pth") as f:
                    variables = th.load(
                        io.BytesIO(f.read()), map_location="cpu", weights_only=True
                    )
                state["state_dict"].update(_dynamics_int_state(variables))
    except pickle.UnpicklingError as err:
        raise CheckpointError(
            f"{str(path)!r} holds objects that safe loading refuses (it may run code) in its "
            f"dynamics-model entries ({err})"
        ) from err
    return state


def _dynamics_int_state(variables: Mapping[str, Any] | None) -> dict[str, Any]:
    # the dynamics model's integer state (elite indices) is kept out of get_parameters() and
    # saved among SB3's torch variables as "dynamics_model.<key>"
    prefix = "dynamics_model."
    return {k[len(prefix):]: v for k, v in (variables or {}).items() if k.startswith(prefix)}


def _trainer_optimizer(model: Any) -> th.optim.Optimizer | None:
    # the optimiser of a dynamics model's trainer (DynamicsModel.trainer.optimizer), if any
    optimizer = getattr(getattr(model, "trainer", None), "optimizer", None)
    return optimizer if isinstance(optimizer, th.optim.Optimizer) else None


def zip_plain_data(path: pathlib.Path) -> dict[str, Any]:
    """The plain (JSON, not pickled) values of an agent zip's ``data`` entry."""
    with zipfile.ZipFile(path) as archive:
        data = json.loads(archive.read("data").decode())
    return {
        k: v for k, v in data.items() if not (isinstance(v, dict) and ":serialized:" in v)
    }


class PersistenceMixin:
    """
    The persistence of :class:`~sb3_mbrl.MBPO`, inside SB3's template: what to save
    (:meth:`_excluded_save_params`, :meth:`_get_torch_save_params`), the dynamics model's
    parameters, the model pool beside the replay buffer, an atomic :meth:`save`, a checked
    :meth:`load` and the safe dynamics-model files.
    """

    def _adopt_saved_config(self) -> None:
        # SB3's load() restores the saved attributes into __dict__ before _setup_model: the
        # zip's plain config becomes the config object (older zips also held copies of its
        # fields, which load(**kwargs) may set too: those fold into it)
        saved = self.__dict__.pop(CONFIG_KEY, None)
        if saved is not None:
            self.config = MBPOConfig.from_dict(saved)
        legacy = {k: self.__dict__.pop(k) for k in LEGACY_ATTRIBUTES if k in self.__dict__}
        self.__dict__.pop("ensemble_kwargs", None)  # derived from the config
        if legacy:
            self.config = fold_legacy_attributes(self.config, legacy)

    # --- the model pool on disk ------------------------------------------------------------
    def save_model_pool(self, path: str | os.PathLike[str]) -> None:
        """Write :attr:`model_pool` to ``path`` (tensors only, loads with ``weights_only``)."""
        self.model_pool.save(path)

    def load_model_pool(self, path: str | os.PathLike[str]) -> None:
        """Read a pool written by :meth:`save_model_pool`; never unpickles objects."""
        self.model_pool.load(path)

    @staticmethod
    def _pool_path(path: Any) -> pathlib.Path | None:
        # beside a replay buffer saved to `path` (SB3 appends .pkl): <path>.pkl.model_pool.pt;
        # none for a file object
        if not isinstance(path, (str, os.PathLike)):
            return None
        p = pathlib.Path(str(path) if str(path).endswith(".pkl") else str(path) + ".pkl")
        return p.with_name(p.name + ".model_pool.pt")

    def save_replay_buffer(self, path: Any) -> None:
        """
        Save the real replay buffer as SB3 does (a pickle, of the user's buffer class) and, for
        a file path, the model pool beside it as ``<path>.model_pool.pt`` (tensors only).
        """
        super().save_replay_buffer(path)
        pool_path = self._pool_path(path)
        if pool_path is not None:
            self.save_model_pool(pool_path)

    def load_replay_buffer(self, path: Any, truncate_last_traj: bool = True) -> None:
        """Load a replay buffer saved by :meth:`save_replay_buffer` (and its model pool, when
        ``<path>.model_pool.pt`` exists). The pickle part is trusted as SB3's is."""
        super().load_replay_buffer(path, truncate_last_traj)
        pool_path = self._pool_path(path)
        if pool_path is not None and pool_path.is_file():
            self.load_model_pool(pool_path)

    # --- save / load -----------------------------------------------------------------------
    def _dynamics_optimizer_name(self) -> str | None:
        model = self.__dict__.get("dynamics_model")
        if model is None:
            return None
        for name in ("optimizer", "trainer.optimizer"):
            obj: Any = model
            for part in name.split("."):
                obj = getattr(obj, part, None)
            if isinstance(obj, th.optim.Optimizer):
                return f"dynamics_model.{name}"
        return None

    def _int_state_names(self) -> list[str]:
        """Non-float tensors of our modules (elite indices): saved as torch variables, kept out
        of :meth:`get_parameters`."""
        model = self.__dict__.get("dynamics_model")
        if model is None:
            return []
        return [
            f"dynamics_model.{k}"
            for k, v in model.state_dict().items()
            if not v.is_floating_point()
        ]

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "dynamics_model",
            "termination_model",
            "model_pool",
            "_layout",
            "_task",
            "_termination",
            "_rollout_generator",
            "_lens_generator",
            "_action_low",
            "_action_high",
            "run_logger",
            "out_dir",
            "_eval_env",
            "_session_start",
            "_sac_step",
            "config",  # saved as plain data (CONFIG_KEY), see save
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        state_dicts = [*state_dicts, "dynamics_model"]
        optim = self._dynamics_optimizer_name()
        if optim is not None:
            state_dicts.append(optim)
        if self.__dict__.get("termination_model") is not None:
            state_dicts += ["termination_model", "termination_model.optimizer"]
        return state_dicts, [*variables, *self._int_state_names()]

    def get_parameters(self) -> dict[str, dict]:
        """SB3's parameter dicts; only float tensors for the dynamics model (its integer
        elite indices are saved alongside, as a torch variable)."""
        params = super().get_parameters()
        if "dynamics_model" in params:
            params["dynamics_model"] = {
                k: v for k, v in params["dynamics_model"].items() if v.is_floating_point()
            }
        return params

    def set_parameters(
        self,
        load_path_or_dict: str | dict[str, Any],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """
        Load parameters from a zip file or a dict (see SB3's ``set_parameters``).

        A zip saved by plain ``SAC`` holds no dynamics model: with ``exact_match=True`` it is
        refused with a clear message; with ``exact_match=False`` its policy, critics and
        optimisers warm-start this MBPO agent (the dynamics model keeps its initial weights).
        """
        params = load_path_or_dict
        saved_ints: dict[str, th.Tensor] = {}
        if not isinstance(params, Mapping):
            from stable_baselines3.common.save_util import load_from_zip_file

            _, params, variables = load_from_zip_file(
                load_path_or_dict, device=device, load_data=False
            )
            saved_ints = _dynamics_int_state(variables)
        if exact_match and "dynamics_model" not in params:
            raise NotAnMBPOFileError(
                "these parameters have no 'dynamics_model': they were probably saved by plain "
                "SAC, not MBPO. To warm-start MBPO from a SAC agent, call "
                "MBPO('MlpPolicy', env, ...).set_parameters(path, exact_match=False)."
            )
        params = dict(params)
        model = self.__dict__.get("dynamics_model")
        if model is not None and isinstance(params.get("dynamics_model"), Mapping):
            # get_parameters() leaves out the integer elite indices: a zip's come from its
            # torch variables; a dict without them keeps the current ones (load() restores
            # the saved ones from the torch variables)
            current = {k: v for k, v in model.state_dict().items() if not v.is_floating_point()}
            params["dynamics_model"] = {**current, **saved_ints, **params["dynamics_model"]}
        super().set_parameters(params, exact_match=exact_match, device=device)

    # --- atomic save, checked load, safe dynamics-model files --------------------------------
    def save(
        self,
        path: str | os.PathLike[str] | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
        *,
        resume_state: bool = False,
    ) -> None:
        """
        Save the agent to a zip file, atomically (see SB3's ``save``).

        The zip is built in memory and written to a temp file beside ``path``, then renamed:
        a failing write (disk full, a dead run directory) leaves the previous file loadable.
        Besides SB3's entries the zip holds ``dynamics_model_config.json``, the plain
        constructor arguments that :meth:`load_dynamics_model` needs to rebuild the model
        without unpickling anything.

        :param path: Where to save (``.zip`` is appended when there is no suffix), or a
            writable file object
        :param exclude: Parameters to exclude in addition to the default ones
        :param include: Parameters that might be excluded but should be included anyway
        :param resume_state: Also store what a resumed run needs to be the same run (the
            real replay buffer, the model pool, every random generator's state, the env
            reset counter): the run directory's ``agent.zip`` has it
        """
        sb3_zip = io.BytesIO()
        super().save(sb3_zip, exclude=exclude, include=include)
        # the config object is excluded from SB3's pickled attributes: its plain dict goes to
        # the `data` entry under the key this format has always used
        buf = with_data_values(sb3_zip.getvalue(), {CONFIG_KEY: self.config.to_dict()})
        with zipfile.ZipFile(buf, mode="a") as archive:
            archive.writestr(DYNAMICS_CONFIG_ENTRY, json.dumps(self._dynamics_config_or_reason()))
            if resume_state:
                self._write_resume_state(archive)
        if isinstance(path, (str, os.PathLike)):
            target = pathlib.Path(path)
            if target.suffix == "":
                target = target.with_name(target.name + ".zip")  # as SB3 names it
            target.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(target, buf.getvalue())
        else:
            path.write(buf.getvalue())

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMBPO],
        path: str | os.PathLike[str] | io.BufferedIOBase,
        env: GymEnv | str | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfMBPO:
        """
        Load an agent saved by :meth:`save` (see SB3's ``load``).

        Warning: like every SB3 zip, the file's ``data`` entry is unpickled and can run code:
        load only files you trust. For the dynamics model alone, :meth:`load_dynamics_model`
        never unpickles.

        The file is checked first, so that a truncated or corrupt zip, a PETS/PILCO
        checkpoint or a zip with missing entries is refused with a message naming the problem
        (:class:`torchrl_mbrl._common.serialization.CheckpointError`).

        :param path: The zip file (``.zip`` may be left out) or a file object
        :param env: The env to run the agent on: a gym env, a VecEnv, or an id (built with
            :func:`torchrl_mbrl.envs.make_env`, as the constructor does)
        :param device: Device to load the agent on
        :param custom_objects: Objects to use instead of the stored ones (see SB3)
        :param print_system_info: Print the saved and current system info
        :param force_reset: Reset the env before training
        :param kwargs: Attributes to change on the loaded agent
        :return: The loaded agent
        """
        out_dir = kwargs.pop("out_dir", None)
        saved: dict[str, Any] = {}
        if isinstance(path, (str, os.PathLike)):
            if pathlib.Path(path).is_dir():  # a run directory: resume it
                out_dir = path if out_dir is None else out_dir
                path = cls.checkpoint_file(path)
            path = existing_zip_path(path)
            check_agent_zip(path)
            saved = zip_plain_data(path)
            if env is None and out_dir is not None:
                env = saved.get("_made_env_id")
                if env is None:
                    raise ValueError(
                        f"{str(path)!r} was trained on an env given as an object: pass env= "
                        "(the same env) to resume it."
                    )
        made_env_id = None
        # zips written before MBPO built gymnasium's standard observation hold no
        # _made_env_observation: their envs had the task's (make_env) observation
        observation = saved.get("_made_env_observation", "make_env") if saved else "standard"
        if isinstance(env, str):
            made_env_id = env
            policy = (saved.get(CONFIG_KEY) or {}).get("policy", "MlpPolicy")
            env = make_env_for(env, policy, observation)
        model = super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
        if made_env_id is not None:
            model._made_env_id = made_env_id
            model._made_env_observation = observation
        model.__dict__.setdefault("_made_env_observation", observation)
        model._resumed = isinstance(path, pathlib.Path) and model._read_resume_state(path)
        model._open_run_dir(
            out_dir, model.config.to_dict(), title=f"MBPO {model.env_id} seed {model.seed}",
            rows=model.history,
        )
        return model

    def _dynamics_config(self) -> dict[str, Any]:
        """Plain-data constructor arguments of :attr:`dynamics_model` (raises ``TypeError``)."""
        model = self.dynamics_model
        kwargs = self.config.dynamics_model_kwargs()
        task = kwargs.pop("task", self._task)
        sizes = self.config.model.model_kwargs()
        cls = type(model)
        return {
            "format": 1,
            "class": f"{cls.__module__}.{cls.__qualname__}",
            "obs_dim": int(self.obs_dim),
            "action_dim": int(self.action_dim),
            "num_members": int(sizes["num_members"]),
            "num_elites": int(sizes["num_elites"]),
            "learn_reward": True,
            "seed": int(getattr(model, "seed", 0 if self.seed is None else self.seed)),
            "task": None if task is None else str(task.env_id),
            "kwargs": to_plain(
                kwargs, leaves="strict", where="ensemble_kwargs",
                why="the dynamics model's constructor arguments cannot be stored safely",
            ),
        }

    def _dynamics_config_or_reason(self) -> dict[str, Any]:
        try:
            return self._dynamics_config()
        except TypeError as err:
            return {"unsupported": str(err)}

    def save_dynamics_model(self, path: str | os.PathLike[str]) -> pathlib.Path:
        """
        Save :attr:`dynamics_model` to a file that loads without unpickling anything.

        The file (``torchrl_mbrl._common.serialization.save_checkpoint``, kind ``"mbpo_dynamics"``)
        holds the
        model's ``state_dict``, its optimiser's state and the plain constructor arguments;
        :meth:`load_dynamics_model` reads it with ``torch.load(..., weights_only=True)``.

        :param path: The file (conventionally ``.pt``), written atomically
        :return: The path written
        """
        state: dict[str, Any] = {
            "config": self._dynamics_config(),
            "state_dict": self.dynamics_model.state_dict(),
        }
        optimizer = _trainer_optimizer(self.dynamics_model)
        if optimizer is not None:
            state["optimizer"] = optimizer.state_dict()
        return save_checkpoint(state, path, kind="mbpo_dynamics")

    @staticmethod
    def load_dynamics_model(
        path: str | os.PathLike[str],
        *,
        device: th.device | str = "cpu",
        dynamics_model_class: type | None = None,
    ) -> th.nn.Module:
        """
        Rebuild the dynamics model from a trusted or untrusted file, never unpickling.

        Accepts a file written by :meth:`save_dynamics_model`, or an MBPO zip written by
        :meth:`save`: of the zip only ``dynamics_model_config.json`` (JSON) and the torch
        entries ``dynamics_model*.pth`` (``weights_only=True``) are read, never the pickled
        ``data`` entry. A file holding anything but tensors and plain containers is refused.

        :param path: The ``.pt`` file or the MBPO zip
        :param device: Device of the rebuilt model (default CPU)
        :param dynamics_model_class: The class to rebuild, when the agent used a custom
            ``dynamics_model_class`` (the loader never imports a class named in a file)
        :return: The model (a :class:`torchrl_mbrl.models.DynamicsModel` by default), with
            its weights, normalisation statistics, elites and optimiser state
        """
        path = existing_zip_path(path)
        state: dict[str, Any]
        if diagnose_zip(path).layout in ("agent", "embedded", "other"):
            state = read_zip_dynamics(path)
        else:
            state = load_checkpoint(path, kind="mbpo_dynamics", loader="MBPO.load_dynamics_model")
        config = state.get("config")
        if not isinstance(config, dict) or "unsupported" in config:
            reason = config.get("unsupported") if isinstance(config, dict) else "missing"
            raise CheckpointError(
                f"{str(path)!r} has no plain-data dynamics-model config ({reason}); load the "
                "agent with MBPO.load (trusted files only) and save_dynamics_model again."
            )
        if dynamics_model_class is None:
            from torchrl_mbrl.models.dynamics import DynamicsModel

            dynamics_model_class = DynamicsModel
        expected = f"{dynamics_model_class.__module__}.{dynamics_model_class.__qualname__}"
        if config.get("class") != expected:
            raise CheckpointError(
                f"{str(path)!r} holds a {config.get('class')} model; pass "
                f"dynamics_model_class={str(config.get('class')).rsplit('.', 1)[-1]} to rebuild it "
                "(the loader never imports classes named in a file)."
            )
        task = None
        if config.get("task") is not None:
            from torchrl_mbrl.envs.tasks import task_for_observation

            try:
                task = task_for_observation(config["task"], config["obs_dim"])
                if task is None:
                    raise KeyError(config["task"])
            except (KeyError, ValueError) as err:
                raise CheckpointError(
                    f"{str(path)!r} was saved with the Task of {config['task']!r}, which is not "
                    "registered here: call torchrl_mbrl.envs.register_task first."
                ) from err
        try:
            model = dynamics_model_class(
                config["obs_dim"],
                config["action_dim"],
                num_members=config["num_members"],
                num_elites=config["num_elites"],
                learn_reward=config["learn_reward"],
                device=device,
                seed=config["seed"],
                task=task,
                **from_plain(config["kwargs"]),
            )
            model.load_state_dict(state["state_dict"])
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise CheckpointError(
                f"{str(path)!r}: its dynamics-model config or weights do not fit together "
                f"({type(err).__name__}: {err})"
            ) from err
        optimizer = _trainer_optimizer(model)
        if state.get("optimizer") is not None and optimizer is not None:
            optimizer.load_state_dict(state["optimizer"])
        return model
