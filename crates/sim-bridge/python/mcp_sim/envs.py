"""Environment construction: Meta-World v3 tasks (v2 names accepted) and gymnasium ids."""

from __future__ import annotations

import numpy as np

# The eight tasks of the paper (Table 2), in its order.
PAPER_TASKS = [
    "button-press-topdown",
    "box-close",
    "sweep",
    "button-press-topdown-wall",
    "dial-turn",
    "sweep-into",
    "drawer-open",
    "lever-pull",
]


class EnvError(Exception):
    """An error reported to the Rust side with a machine-readable kind."""

    kind = "env_error"

    def __init__(self, message: str, **extra):
        super().__init__(message)
        self.extra = extra


class UnknownTask(EnvError):
    kind = "unknown_task"


class EpisodeOver(EnvError):
    kind = "episode_over"


def _metaworld():
    import metaworld  # noqa: F401  (slow import, done once per worker)

    return metaworld


def metaworld_tasks() -> list[str]:
    """Every Meta-World v3 task name without its version suffix, paper tasks first."""
    names = [n[: -len("-v3")] for n in _metaworld().ALL_V3_ENVIRONMENTS]
    return PAPER_TASKS + sorted(n for n in names if n not in PAPER_TASKS)


def resolve(name: str) -> tuple[str, str]:
    """Map a user-facing name to (`metaworld` | `gymnasium`, canonical id).

    `drawer-open`, `drawer-open-v2` and `drawer-open-v3` all mean Meta-World `drawer-open-v3`.
    Anything registered with gymnasium (e.g. `Ant-v5`) is a gymnasium id.
    """
    base = name.strip()
    for suffix in ("-v2", "-v3"):
        if base.endswith(suffix):
            base = base[: -len(suffix)]
            break
    mw = _metaworld()
    if f"{base}-v3" in mw.ALL_V3_ENVIRONMENTS:
        return "metaworld", f"{base}-v3"
    import gymnasium as gym

    if name in gym.registry and not name.startswith("Meta-World/"):
        return "gymnasium", name
    raise UnknownTask(
        f"unknown task {name!r}; Meta-World tasks are: {', '.join(metaworld_tasks())} "
        "(v2 names map to v3); any registered gymnasium id such as Ant-v5 works too",
        name=name,
        valid=metaworld_tasks(),
    )


class _Episodic:
    """Episode bookkeeping shared by every env kind: the horizon truncates, a finished
    episode must be reset before it is stepped again."""

    horizon: int
    env = None
    t = 0
    done = True

    def _begin(self, obs) -> np.ndarray:
        self.t = 0
        self.done = False
        return np.asarray(obs).reshape(-1)

    def step(self, action: np.ndarray):
        if self.done:
            raise EpisodeOver("step after the end of an episode; reset this env first")
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        truncated = bool(truncated) or self.t >= self.horizon
        self.done = bool(terminated) or truncated
        return np.asarray(obs).reshape(-1), float(reward), bool(terminated), truncated, bool(info.get("success", False))

    def close(self):
        self.env.close()


class MetaWorldEnv(_Episodic):
    """One Meta-World v3 task with goal-observable 39-d observations.

    `reset(seed)` draws object and goal positions from `seed` alone, so the same seed gives
    the same episode start in any worker.
    """

    def __init__(self, env_id: str):
        mw = _metaworld()
        mt1 = mw.MT1(env_id, seed=0)
        self.env = mt1.train_classes[env_id]()
        # set_task initialises the env (goal observable in MT1); then unfreeze the random
        # vector so that every reset samples positions from the env's seeded generator.
        self.env.set_task(mt1.train_tasks[0])
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.horizon = int(self.env.max_path_length)
        self.obs_dim = int(self.env.observation_space.shape[0])
        self.act_low = self.env.action_space.low.astype(np.float32)
        self.act_high = self.env.action_space.high.astype(np.float32)

    def reset(self, seed: int) -> np.ndarray:
        self.env.seed(int(seed))
        return self._begin(self.env.reset()[0])


class GymEnv(_Episodic):
    """Any registered gymnasium environment with a Box action space."""

    def __init__(self, env_id: str):
        import gymnasium as gym

        self.env = gym.make(env_id)
        space = self.env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise EnvError(f"{env_id} has a {type(space).__name__} action space; only Box is supported")
        self.horizon = int(self.env.spec.max_episode_steps or 1000)
        self.obs_dim = int(np.prod(self.env.observation_space.shape))
        self.act_low = space.low.astype(np.float32)
        self.act_high = space.high.astype(np.float32)

    def reset(self, seed: int) -> np.ndarray:
        return self._begin(self.env.reset(seed=int(seed))[0])


def make(name: str):
    """Returns (kind, canonical id, env)."""
    kind, env_id = resolve(name)
    env = MetaWorldEnv(env_id) if kind == "metaworld" else GymEnv(env_id)
    return kind, env_id, env
