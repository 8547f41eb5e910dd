"""The policy a command plays (evaluate, replay): a checkpoint or a scripted policy of models/registry.py,
and the environment it plays in (the checkpoint's, or the default EnvConfig for a scripted policy, with the
command line's `case`, `aircraft`, `simulator` and `env.FIELD=value` on top)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Optional

from atc_torchrl.commands.app import env_overrides, set_path
from atc_torchrl.errors import ConfigError


def check_policy_source(opts, counts):
    """The checks every command that plays one policy shares: the `counts` fields are positive integers,
    aircraft too when given, and exactly one of checkpoint= and policy= (a registered scripted policy)."""
    from atc_torchrl.models.registry import SCRIPTED, scripted

    for name in counts:
        v = getattr(opts, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{name} = {v!r}: must be a positive integer")
    if opts.aircraft is not None and opts.aircraft < 1:
        raise ConfigError(f"aircraft = {opts.aircraft!r}: must be a positive integer")
    if (opts.checkpoint is None) == (opts.policy is None):
        raise ConfigError("give either checkpoint=PATH (a trained policy) or policy=" + "|".join(SCRIPTED)
                          + " (a scripted reference)")
    if opts.policy is not None:
        scripted(opts.policy)


@dataclass
class PolicySource:
    """A checkpoint's network and training config (net, train_cfg, payload), or a scripted entry."""

    seed: int  # the run seed: the command's seed=, else the checkpoint's (0 for a scripted policy)
    env: dict  # the environment's fields before the command line's
    net: Any = None
    train_cfg: Any = None
    payload: Optional[dict] = None
    scripted: Any = None  # models.registry.Scripted

    def scripted_policy(self, stream: str):
        """The scripted policy, its actions (where it draws any) from the stream "<stream>/actions"."""
        from atc_torchrl.utils.seeding import derive_seed

        return self.scripted.build(derive_seed(self.seed, f"{stream}/actions"))


def load_source(opts) -> PolicySource:
    """opts.checkpoint loaded (an unreadable one is one ConfigError), or opts.policy's registry entry."""
    from atc_torchrl.envs.config import EnvConfig
    from atc_torchrl.models.registry import scripted

    if opts.checkpoint is not None:
        from atc_torchrl.checkpoint import load_checkpoint, network_from_checkpoint

        payload = load_checkpoint(opts.checkpoint)
        net, train_cfg = network_from_checkpoint(payload, opts.checkpoint)
        seed = opts.seed if opts.seed is not None else train_cfg.seed
        return PolicySource(seed, asdict(train_cfg.env), net.to(opts.device), train_cfg, payload)
    seed = opts.seed if opts.seed is not None else 0
    return PolicySource(seed, asdict(EnvConfig()), scripted=scripted(opts.policy))


def env_config(source: PolicySource, opts, cfg, overrides: list[str]):
    """The EnvConfig to play in: the source's, then env.FIELD=... of the command line, then case, aircraft and
    simulator, then what the scripted policy needs (its simulator; its env fields). A bad combination is one
    ConfigError, before any work."""
    from atc_torchrl.config import typed
    from atc_torchrl.envs.config import EnvConfig

    env = source.env
    for path, value in env_overrides(overrides, cfg).items():
        set_path(env, path, value)
    for key in ("case", "aircraft", "simulator"):
        if getattr(opts, key) is not None:
            env[key] = getattr(opts, key)
    entry = source.scripted
    if entry is not None and entry.simulator is not None and env["simulator"] != entry.simulator:
        raise ConfigError(f"policy={opts.policy} ({entry.label}) needs simulator={entry.simulator}: add "
                          f"simulator={entry.simulator} (simulator is {env['simulator']!r})")
    for path, value in (entry.env.items() if entry is not None else ()):
        set_path(env, path, value)
    env = typed(EnvConfig, env)
    if source.train_cfg is not None:  # a network reads the observation it trained on: its widths and meaning
        trained = source.train_cfg.env.features
        if env.features != trained:
            raise ConfigError(f"env.features={env.features}: the checkpoint's network reads env.features={trained}; "
                              f"leave env.features out (or give a checkpoint trained with env.features={env.features})")
        check_advisory(env, source.train_cfg.env)
    return env


def check_advisory(env, trained) -> None:
    """A network trained with an advisory lever on reads 3 ownship columns more (the advisory state,
    envs/advisory.py): the env it plays in must have one on too, and one trained with none on must have none."""
    from atc_torchrl.envs.advisory import enabled, settings

    if enabled(env) != enabled(trained):
        raise ConfigError(
            f"advisory levers {settings(env)}: the checkpoint's network was trained with {settings(trained)} and "
            f"reads {'the' if enabled(trained) else 'no'} advisory state columns; leave env.advisory, "
            "env.advisory_min_interval_s and env.reward.change_psi out (the checkpoint's own), or turn "
            f"{'at least one lever on' if enabled(trained) else 'every lever off'}")
