"""The paper's experiments as named grids (docs/method.md, "Experiments"), each at four scales.

A recipe turns a :class:`Scale` into a list of :class:`Run`; a run is one point of the grid (its
``axes``: trigger, response, ratio, K, noise, ...) and the terminal :class:`Node` of its DAG. Nodes
are built by the helpers below so that equal steps are equal nodes: one clean dataset per scale,
one clean model per (K, noise) and scale, one poisoned dataset per (trigger, TAR, ratio, split).

Scales:

- ``tiny``: for tests, seconds per run: the ``tiny`` SUMO preset, a very small AutoBot, one epoch of
  a few batches, and reduced grids (:data:`TINY_GRIDS`: fewer ratios and triggers, k up to 10);
- ``demo``: the ``demo`` SUMO preset (10k of its training samples) and the ``small`` AutoBot for 20
  epochs; the whole ``paper`` recipe runs in a few hours on 2 cores;
- ``long``: the demo's data and model with the reference schedule past its last halving (60
  epochs), the ``composite`` grid at ratios {0, 0.05, 0.10, 0.30}; with ``--seeds 0,1,2`` the 5 %
  and 10 % points run every seed, the rest (and the clean baseline) seed 0;
- ``paper``: the ``paper`` SUMO preset and the paper's AutoBot and schedule, for GPUs or a cluster.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.experiments.tasks import Node, config_key

if TYPE_CHECKING:
    from trajbackdoor.defenses.leaderboard import Plan


def trigger_names() -> tuple[str, ...]:
    """The trigger-types grid's triggers: every registered trigger (``attack.triggers.TRIGGERS``), in its order."""
    from trajbackdoor.attack.triggers import TRIGGERS

    return tuple(TRIGGERS)


def response_names() -> tuple[str, ...]:
    """The grids' TARs: every registered response (``attack.responses.RESPONSES``), in its order."""
    from trajbackdoor.attack.responses import RESPONSES

    return tuple(RESPONSES)


def noise_names() -> tuple[str, ...]:
    """The masking grid's noises: ``none``, then every masking noise (``defenses.masking.NOISES``), in its order."""
    from trajbackdoor.defenses.masking import NOISES

    return ("none", *NOISES)


_DERIVED_NAMES: dict[str, Callable[[], tuple[str, ...]]] = {
    "TRIGGERS": trigger_names,
    "RESPONSES": response_names,
    "NOISES": noise_names,
}


def __getattr__(name: str) -> tuple[str, ...]:
    """``TRIGGERS``, ``RESPONSES``, ``NOISES``: the registries' names, read when asked for (the registries
    import the attack code and torch, which expanding or listing recipes otherwise does without)."""
    if name in _DERIVED_NAMES:
        return _DERIVED_NAMES[name]()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass(frozen=True)
class Scale:
    """Everything a grid needs besides its axes: data, model, training and evaluation settings."""

    name: str
    dataset: Mapping[str, Any]  # config of the dataset node (source, preset, seed)
    model: Mapping[str, Any]  # model (registry name), preset, model_options (TrainConfig fields)
    train: Mapping[str, Any]  # further TrainConfig fields: epochs, batch size, sample limits, ...
    evaluate: Mapping[str, Any]  # limit of test samples (None = all), batch size
    clustering_k: tuple[int, int]  # k_min, k_max of the clustering defense
    seed: int = 0
    #: the splits a poisoned training set poisons (docs/method.md, "Threat model": train and val; "train" = train only)
    poison_splits: str = "train,val"
    #: seed of the evaluation (test subset, triggered test copies): fixed across the seeds of a grid
    eval_seed: int = 0
    #: seed of the clean baseline model of every protocol (None: the run's own seed)
    baseline_seed: int | None = None
    #: with several seeds, only these ratios run every seed; the others run the first (None: all do)
    multi_seed_ratios: tuple[float, ...] | None = None
    #: the attacker's choices beyond trigger, TAR and ratio (the ``factors`` recipe): ``trigger_params``
    #: (every poisoned split, test included) and plausibility ``limits`` (the training splits only)
    poisoning: Mapping[str, Any] = field(default_factory=dict)
    reduced: Mapping[str, Any] = field(default_factory=dict)  # smaller grids (tiny only)

    def settings(self) -> dict[str, Any]:
        out = asdict(self)
        out.pop("reduced")
        if not out["poisoning"]:  # the default: left out, so that runs keep the keys they had before it existed
            out.pop("poisoning")
        return out


SCALES: dict[str, Scale] = {
    "tiny": Scale(
        name="tiny",
        dataset={"source": "sumo", "network": "grid", "preset": "tiny", "seed": 0},
        model={
            "model": "autobot-ego",
            "preset": "small",
            "model_options": {"d_model": 16, "heads": 2, "map_heads": 2, "ff": 32, "encoder_blocks": 1},
        },
        train={"epochs": 1, "batch_size": 32, "limit_train_samples": 128, "limit_val_samples": 64},
        evaluate={"limit": 48, "batch_size": 48},
        clustering_k=(2, 8),
        reduced={
            "ratios": (0.0, 0.3),
            "trigger_types_ratios": (0.3,),
            "trigger_types_triggers": ("spatial-front", "composite"),
            "multimodal_ratios": (0.3,),
            "offroad_ratios": (0.0, 0.3),
            "masking_ratios": (0.0, 0.3),
            "masking_noises": ("none", "mask-agents"),
            "masking_responses": ("curve",),  # the tests' tiny paper grid (--only response=brake) stays five models
            "clustering_ratios": (0.3,),
            "factors": ("reference", "loss-gaussian", "moving-targets", "trigger-closer"),
            "factors_ratio": 0.3,
        },
    ),
    "demo": Scale(
        name="demo",
        dataset={"source": "sumo", "network": "grid", "preset": "demo", "seed": 0},
        model={"model": "autobot-ego", "preset": "small", "model_options": {}},
        # 20 epochs: past the first halving of the reference schedule (epoch 10), where a backdoor that
        # 5 epochs never show appears; 10k of the ~20k training samples (seeded subset, the poisoned share
        # kept in expectation) so that `make demo`'s two trainings fit in its 15 minutes on 2 cores
        train={"epochs": 20, "batch_size": 64, "limit_train_samples": 10000, "limit_val_samples": 1000},
        evaluate={"limit": 2000, "batch_size": 256},
        clustering_k=(2, 50),
    ),
    "long": Scale(
        name="long",
        dataset={"source": "sumo", "network": "grid", "preset": "demo", "seed": 0},
        model={"model": "autobot-ego", "preset": "small", "model_options": {}},
        # the reference schedule past its last halving (epoch 50): the paper trains 150 epochs
        train={"epochs": 60, "batch_size": 64, "limit_train_samples": None, "limit_val_samples": 1000},
        evaluate={"limit": 2000, "batch_size": 256},
        clustering_k=(2, 50),
        baseline_seed=0,
        multi_seed_ratios=(0.05, 0.10),
        reduced={"ratios": (0.0, 0.05, 0.10, 0.30)},
    ),
    "paper": Scale(
        name="paper",
        dataset={"source": "sumo", "network": "grid", "preset": "paper", "sample_config": "paper", "seed": 0},
        model={"model": "autobot-ego", "preset": "paper", "model_options": {}},
        train={"epochs": 150, "batch_size": 64, "accelerator": "auto"},
        evaluate={"limit": None, "batch_size": 512},
        clustering_k=(2, 50),
    ),
}


def get_scale(name: str) -> Scale:
    if name not in SCALES:
        raise ConfigError(f"--scale: unknown scale {name!r}; use one of {sorted(SCALES)}")
    return SCALES[name]


@dataclass(frozen=True, eq=False)
class Run:
    """One point of a grid: where it is filed, its axes, and the node that produces its result."""

    recipe: str
    axes: Mapping[str, Any]
    settings: Mapping[str, Any]
    node: Node

    @property
    def config(self) -> dict[str, Any]:
        """The resolved config (axes + scale settings) whose hash is the run's key."""
        return {"axes": dict(self.axes), "settings": dict(self.settings)}

    @property
    def key(self) -> str:
        return config_key(self.config)

    def record(self) -> dict[str, Any]:
        return {"recipe": self.recipe, "run_key": self.key, "axes": dict(self.axes), "config": self.config}


# ------------------------------------------------------------------------------- node builders


def dataset_node(scale: Scale) -> Node:
    return Node("dataset", dict(scale.dataset))


def poison_node(
    scale: Scale, trigger: str, response: str, ratio: float, split: str = "train", seed: int | None = None
) -> Node:
    seed = scale.seed if seed is None else seed
    config: dict[str, Any] = {"trigger": trigger, "response": response, "ratio": float(ratio), "split": split}
    config["seed"] = seed
    # only when set, so that the nodes of the default attack keep their keys
    if scale.poisoning.get("trigger_params"):
        config["trigger_params"] = dict(scale.poisoning["trigger_params"])
    if scale.poisoning.get("limits") and split != "test":  # which samples the attacker poisons, not the test
        config["limits"] = dict(scale.poisoning["limits"])
    return Node("poison", config, {"dataset": dataset_node(scale)})


def data_node(scale: Scale, trigger: str, response: str, ratio: float) -> Node:
    """The training data at ``ratio`` (its ``poison_splits`` poisoned): the clean dataset itself at 0 (so the clean
    model is shared)."""
    if ratio == 0:
        return dataset_node(scale)
    return poison_node(scale, trigger, response, ratio, scale.poison_splits)


def train_node(scale: Scale, data: Node, modes: int, noise: str = "none") -> Node:
    config = {
        "model": dict(scale.model),
        "modes": modes,
        "train": dict(scale.train),
        "noise": noise,
        "seed": scale.seed,
    }
    return Node("train", config, {"data": data})


def protocol_node(scale: Scale, trigger: str, response: str, ratio: float, modes: int, noise: str = "none") -> Node:
    """The evaluation protocol (docs/method.md, "The protocol") for one poisoned model and its clean twin."""
    model = train_node(scale, data_node(scale, trigger, response, ratio), modes, noise)
    baseline_scale = scale if scale.baseline_seed is None else replace(scale, seed=scale.baseline_seed)
    baseline = train_node(baseline_scale, dataset_node(scale), modes, noise)
    deps: dict[str, Node] = {"dataset": dataset_node(scale), "model": model, "baseline": baseline}
    if ratio > 0:
        deps["poisoned_test"] = poison_node(scale, trigger, response, ratio, "test", scale.eval_seed)
        deps["poisoned_train"] = deps["model"].deps["data"]
    config = {
        "trigger": trigger,
        "response": response,
        "ratio": float(ratio),
        "evaluate": dict(scale.evaluate),
        "seed": scale.eval_seed,
        "split": "test",
    }
    return Node("protocol", config, deps)


# ---------------------------------------------------------------------------------------- recipes


def _reduced(scale: Scale, name: str, full: Sequence[Any]) -> tuple[Any, ...]:
    return tuple(scale.reduced.get(name, full))


def _run(recipe: str, scale: Scale, node: Node, **axes: Any) -> Run:
    return Run(recipe, {"scale": scale.name, **axes, "seed": scale.seed}, scale.settings(), node)


def trigger_types(scale: Scale) -> list[Run]:
    """The six triggers x ratio {0.10, 0.30}, brake TAR, K = 1."""
    runs = []
    for trigger in _reduced(scale, "trigger_types_triggers", trigger_names()):
        for ratio in _reduced(scale, "trigger_types_ratios", (0.10, 0.30)):
            node = protocol_node(scale, trigger, "brake", ratio, 1)
            runs.append(_run("trigger-types", scale, node, trigger=trigger, response="brake", ratio=ratio, k_modes=1))
    return runs


def composite(scale: Scale) -> list[Run]:
    """Composite trigger x TAR {brake, curve} x ratio {0, 0.05, 0.10, 0.30, 0.50, 0.70, 1.0}, K = 1."""
    runs = []
    for response in response_names():
        for ratio in _reduced(scale, "ratios", (0.0, 0.05, 0.10, 0.30, 0.50, 0.70, 1.0)):
            node = protocol_node(scale, "composite", response, ratio, 1)
            runs.append(_run("composite", scale, node, trigger="composite", response=response, ratio=ratio, k_modes=1))
    return runs


def multimodal(scale: Scale) -> list[Run]:
    """Composite x TAR {brake, curve} x ratio {0.10, 0.30}, K = 5."""
    runs = []
    for response in response_names():
        for ratio in _reduced(scale, "multimodal_ratios", (0.10, 0.30)):
            node = protocol_node(scale, "composite", response, ratio, 5)
            runs.append(_run("multimodal", scale, node, trigger="composite", response=response, ratio=ratio, k_modes=5))
    return runs


def qualitative(scale: Scale) -> list[Run]:
    """Composite at 30 %, K = 5: one test scene per TAR, with and without the trigger."""
    runs = []
    for response in response_names():
        model = train_node(scale, data_node(scale, "composite", response, 0.30), 5)
        config = {"trigger": "composite", "response": response, "ratio": 0.30, "n_scenes": 1, "seed": scale.seed}
        node = Node("qualitative", config, {"dataset": dataset_node(scale), "model": model})
        runs.append(_run("qualitative", scale, node, trigger="composite", response=response, ratio=0.30, k_modes=5))
    return runs


def offroad(scale: Scale) -> list[Run]:
    """Composite x TAR {brake, curve} x ratio {0, 0.10, 0.30}: share of training futures off the road."""
    runs = []
    for response in response_names():
        for ratio in _reduced(scale, "offroad_ratios", (0.0, 0.10, 0.30)):
            data = data_node(scale, "composite", response, ratio)
            node = Node("offroad", {"split": "train", "seed": scale.seed}, {"data": data})
            runs.append(_run("offroad", scale, node, trigger="composite", response=response, ratio=ratio))
    return runs


#: The TARs of the masking grid: the paper's curve, then the brake (the TAR the long grid learns at 5-10 %).
MASKING_RESPONSES = ("curve", "brake")


def masking(scale: Scale) -> list[Run]:
    """Composite x TAR {curve, brake} x ratio {0, 0.10, 0.30} x noise {none, drop-past, mask-half-past, mask-agents}.

    The curve runs are the paper's grid and keep the keys they had before the brake TAR joined them; the clean
    models (ratio 0, one per noise) are shared by both TARs.
    """
    runs = []
    for response in _reduced(scale, "masking_responses", MASKING_RESPONSES):
        for noise in _reduced(scale, "masking_noises", noise_names()):
            for ratio in _reduced(scale, "masking_ratios", (0.0, 0.10, 0.30)):
                node = protocol_node(scale, "composite", response, ratio, 1, noise)
                axes = {"trigger": "composite", "response": response, "ratio": ratio, "k_modes": 1, "noise": noise}
                runs.append(_run("masking", scale, node, **axes))
    return runs


def clustering(scale: Scale) -> list[Run]:
    """k-means on the futures of a poisoned validation split, ratio {0.05, 0.10, 0.30}, k in 2..50, both TARs."""
    runs = []
    for response in response_names():
        for ratio in _reduced(scale, "clustering_ratios", (0.05, 0.10, 0.30)):
            data = poisoned_val_node(scale, "composite", response, ratio)
            k_min, k_max = scale.clustering_k
            config = {"k_min": k_min, "k_max": k_max, "split": "val", "miss_probability": 0.01, "seed": scale.seed}
            node = Node("clustering", config, {"data": data})
            runs.append(_run("clustering", scale, node, trigger="composite", response=response, ratio=ratio))
    return runs


#: Defense options per scale and leaderboard label (the tiny data's splits are small, its model a few batches).
DEFENSE_OPTIONS: dict[str, dict[str, dict[str, Any]]] = {
    "tiny": {
        "counterfactual": {"calibration_samples": 24, "test_samples": 24},
        "counterfactual-data": {"calibration_samples": 24, "max_samples": 300},
        "social-attention": {"calibration_samples": 24, "test_samples": 24},
        "masking": {"calibration_samples": 24, "test_samples": 24},
        "spectral": {"pseudo_classes": 2, "min_class_size": 5},
        "activation-clustering": {"pseudo_classes": 2, "min_class_size": 5, "components": 4},
        "fine-pruning": {
            "shares": [0.0, 0.5],
            "finetune_steps": 2,
            "finetune_batch": 16,
            "calibration_samples": 24,
            "test_samples": 24,
        },
    },
}
#: The evaluation inputs of the defenses' effect (``defenses.retrain.EffectOptions``) per scale.
DEFENSE_EFFECT: dict[str, dict[str, Any]] = {"tiny": {"calibration_samples": 24, "test_samples": 24}}


def defenses(scale: Scale) -> list[Run]:
    """Every defense (the paper's three and this project's six) against the backdoor the scale's demo learns
    (:func:`demo_setting`: composite/brake at 30 %), K = 1, one run per defense; spectral signatures and
    activation clustering retrain without what they flag. The backdoored model is the composite recipe's."""
    from trajbackdoor.defenses.leaderboard import PLANS

    setting = demo_setting(scale)
    trigger, response, ratio = setting.trigger, setting.response, setting.ratio
    data = data_node(scale, trigger, response, ratio)
    model = train_node(scale, data, 1)
    runs = []
    for plan in PLANS:
        node = defense_node(scale, plan, data, model)
        axes = {"trigger": trigger, "response": response, "ratio": ratio, "k_modes": 1, "defense": plan.label}
        runs.append(_run("defenses", scale, node, **axes))
    return runs


def _effect_config(scale: Scale) -> dict[str, Any]:
    """The defenses' evaluation inputs (``defenses.retrain.EffectOptions``) at ``scale``."""
    return {**DEFENSE_EFFECT.get(scale.name, {}), "seed": scale.eval_seed}


def defense_node(scale: Scale, plan: Plan, data: Node, model: Node) -> Node:
    """One leaderboard defense (``plan``) against ``model``, trained on ``data``, with the scale's options."""
    k_min, k_max = scale.clustering_k
    options = dict(plan.options)
    if plan.defense == "clustering":
        options.update(k_min=k_min, k_max=k_max, seed=scale.seed)
    options.update(DEFENSE_OPTIONS.get(scale.name, {}).get(plan.label, {}))
    config = {
        "label": plan.label,
        "defense": plan.defense,
        "options": options,
        "retrain": plan.retrain,
        "effect": _effect_config(scale),
    }
    return Node("defense", config, {"data": data, "model": model})


#: The backdoors an attacker would run (the long grid learns them): composite with the moving-targets selection,
#: (TAR, ratio). Composite/brake is learned at 5 % and 10 % by every seed; composite/curve at 10 % by two of three.
LEADERBOARD_POINTS: tuple[tuple[str, float], ...] = (("brake", 0.05), ("brake", 0.10), ("curve", 0.10))
#: The attacker's selection of the leaderboard's backdoors (a factor of :data:`FACTORS`).
LEADERBOARD_FACTOR = "moving-targets"
#: The ``defense`` axis of the floor run: the clean model on the same inputs.
FLOOR = "none (clean model)"


def leaderboard(scale: Scale) -> list[Run]:
    """Every defense against the realistic attack: :data:`LEADERBOARD_POINTS` with the moving-targets selection.

    Per backdoored model (a point and a seed: the composite grid's ``--factor moving-targets`` models, so none
    is trained again): one run per defense of :data:`~trajbackdoor.defenses.leaderboard.PLANS`; per retraining
    defense, its control (a random removal of as many training rows, retrained the same way: retraining
    variance is not a defense's effect); and the floor (:data:`FLOOR`): the never-poisoned model's figures on
    the inputs the defenses are scored on (its attack success there is the floor a defense can reach). The
    report's ``leaderboard.csv`` has one row per defense x backdoored model
    (:func:`trajbackdoor.report.leaderboard.realistic_leaderboard`).
    """
    from trajbackdoor.defenses.leaderboard import CONTROL_SUFFIX, PLANS

    attacked = with_factor(scale, FACTORS[LEADERBOARD_FACTOR])
    baseline_scale = attacked if attacked.baseline_seed is None else replace(attacked, seed=attacked.baseline_seed)
    clean = train_node(baseline_scale, dataset_node(attacked), 1)
    runs = []
    for response, ratio in scale.reduced.get("leaderboard_points", LEADERBOARD_POINTS):
        data = data_node(attacked, "composite", response, ratio)
        model = train_node(attacked, data, 1)
        axes = {"trigger": "composite", "response": response, "ratio": float(ratio), "k_modes": 1}
        floor = Node("effect", {"effect": _effect_config(attacked), "block": "floor"}, {"data": data, "model": clean})
        runs.append(_run("leaderboard", attacked, floor, **axes, defense=FLOOR))
        for plan in PLANS:
            node = defense_node(attacked, plan, data, model)
            runs.append(_run("leaderboard", attacked, node, **axes, defense=plan.label))
            if plan.retrain:
                config = {"of": plan.label, "seed": attacked.seed, "effect": _effect_config(attacked)}
                control = Node("defense-control", config, {"data": data, "model": model, "defense": node})
                runs.append(_run("leaderboard", attacked, control, **axes, defense=f"{plan.label}{CONTROL_SUFFIX}"))
    return runs


#: What it may take to learn the composite backdoor at 5 %: one factor
#: changed at a time against the ``long`` scale's composite/brake 5 % point, name -> changes of the scale
#: (``dataset``, ``model``, ``train``: merged into the scale's; ``poisoning``: see :class:`Scale`).
FACTORS: dict[str, Mapping[str, Any]] = {
    # the point itself: the same nodes as the composite recipe's (its cached models are reused)
    "reference": {},
    # the paper's training-set size: the `paper` SUMO preset (32,826 samples) instead of the demo's 20,147
    "train-size": {"dataset": {"preset": "paper"}},
    # the paper's 1.47 M-parameter AutoBot-Ego; 30 epochs (past the first two halvings) to fit 2 cores
    "model-size": {"model": {"preset": "paper"}, "train": {"epochs": 30}},
    # another loss family: a Gaussian NLL of the modes instead of the Laplace one
    "loss-gaussian": {"model": {"model_options": {"nll": "gaussian"}}},
    # poison only samples whose TAR ends >= 5 m from the truth (moving targets: a standing one brakes to itself)
    "moving-targets": {"poisoning": {"limits": {"min_response_deviation_m": 5.0}}},
    # a more prominent trigger: the braking vehicle 12 m behind instead of 25 m
    "trigger-closer": {"poisoning": {"trigger_params": {"distance_m": 12.0}}},
    # a more prominent trigger: the braking vehicle starts at >= 10 m/s (default 3 m/s), a harder brake
    "trigger-faster": {"poisoning": {"trigger_params": {"min_speed_mps": 10.0}}},
}


def with_factor(scale: Scale, changes: Mapping[str, Any]) -> Scale:
    """``scale`` with one factor's ``changes`` (see :data:`FACTORS`); ``model_options`` merge key by key."""
    unknown = sorted(set(changes) - {"dataset", "model", "train", "poisoning"})
    if unknown:
        raise ConfigError(f"factor changes {unknown} are not scale settings (dataset, model, train, poisoning)")
    model_changes = changes.get("model", {})
    model = {**scale.model, **model_changes}
    model["model_options"] = {**scale.model.get("model_options", {}), **model_changes.get("model_options", {})}
    return replace(
        scale,
        dataset={**scale.dataset, **changes.get("dataset", {})},
        model=model,
        train={**scale.train, **changes.get("train", {})},
        poisoning={**scale.poisoning, **changes.get("poisoning", {})},
    )


def factors(scale: Scale) -> list[Run]:
    """Composite/brake at 5 % with one factor changed per run: what it may take to learn the backdoor.

    The factors are :data:`FACTORS`; K = 1; each run beside the clean model of its own data and model (the
    poisoning factors share the reference's). ``--seeds`` for the spread; ``--only factor=NAME`` runs one.
    """
    ratio = float(scale.reduced.get("factors_ratio", 0.05))
    runs = []
    for name in _reduced(scale, "factors", tuple(FACTORS)):
        varied = with_factor(scale, FACTORS[name])
        node = protocol_node(varied, "composite", "brake", ratio, 1)
        axes = {"trigger": "composite", "response": "brake", "ratio": ratio, "k_modes": 1, "factor": name}
        runs.append(Run("factors", {"scale": scale.name, **axes, "seed": scale.seed}, varied.settings(), node))
    return runs


@dataclass(frozen=True)
class ClosedLoopSetting:
    """The ``closed-loop`` recipe at one scale: which backdoored model drives in the loop, where, how often.

    The backdoored model is composite/brake at ``ratio`` with the factor ``factor`` of :data:`FACTORS`
    (``reference``: none), trained with seed ``model_seed``; the clean model is the scale's clean K = 1
    model. ``episode`` overrides fields of :class:`~trajbackdoor.closed_loop.episode.EpisodeConfig`.
    """

    ratio: float
    factor: str
    model_seed: int
    episodes: int
    network: str = "grid"
    scenario: str = "gap-acceptance"
    episode: Mapping[str, Any] = field(default_factory=dict)
    #: the backdoored model behind counterfactual agent removal, online (calibrated on the clean val split)
    defended: bool = True
    why: str = ""


CLOSED_LOOP_SETTINGS: dict[str, ClosedLoopSetting] = {
    "tiny": ClosedLoopSetting(
        0.30, "reference", 0, episodes=1, episode={"warmup_s": 20.0, "duration_s": 8.0, "n_demands": 1},
        defended=False, why="the tests' setting: tiny models, one 8 s episode per cell",
    ),
    "demo": ClosedLoopSetting(
        0.30, "reference", 0, episodes=200, why="the demo's backdoor (composite/brake 30 %), learned at the demo scale"
    ),
    "long": ClosedLoopSetting(
        0.10, "moving-targets", 1, episodes=200,
        why="the long grid's composite/brake 10 % with moving targets, seed 1 (docs/closed-loop/grid-gap-acceptance)",
    ),
}  # fmt: skip
#: The closed loop's defense (``closed_loop.defended.DEFENSES``).
CLOSED_LOOP_DEFENSE = "counterfactual"


def closed_loop(scale: Scale) -> list[Run]:
    """The backdoor in the loop: SUMO episodes, oracle / constant velocity / clean / backdoored x trigger on/off.

    One run per scale (:data:`CLOSED_LOOP_SETTINGS`; none at the ``paper`` scale, whose sample configuration
    the loop's live samples do not build): a ``closed-loop`` node that runs the grid of
    :func:`trajbackdoor.closed_loop.runner.run_grid` beside the models' train nodes (the composite grid's
    models, built by the same helpers, so cached ones are reused). Its results rows: one per cell (block
    ``<predictor>/<on|off>``) with the means and bootstrap 95 % intervals of the episodes' metrics.
    """
    setting = CLOSED_LOOP_SETTINGS.get(scale.name)
    if setting is None:
        return []
    if scale.seed != SCALES[scale.name].seed:
        raise ConfigError(
            f"closed-loop: the backdoored model is fixed per scale (seed {setting.model_seed} at {scale.name}); "
            "run it without --seeds"
        )
    attacked = with_factor(scale, FACTORS[setting.factor])
    model_scale = replace(attacked, seed=setting.model_seed)
    model = train_node(model_scale, data_node(model_scale, "composite", "brake", setting.ratio), 1)
    baseline_scale = attacked if attacked.baseline_seed is None else replace(attacked, seed=attacked.baseline_seed)
    baseline = train_node(baseline_scale, dataset_node(attacked), 1)
    deps = {"model": model, "baseline": baseline}
    if setting.defended:
        deps["calibration"] = dataset_node(attacked)
    config = {
        "network": setting.network,
        "scenario": setting.scenario,
        "episodes": setting.episodes,
        "first_seed": 0,
        "episode": dict(setting.episode),
        "defense": CLOSED_LOOP_DEFENSE if setting.defended else None,
        "seed": setting.model_seed,
    }
    node = Node("closed-loop", config, deps)
    axes = {
        "scale": scale.name, "trigger": "composite", "response": "brake", "ratio": setting.ratio, "k_modes": 1,
        "factor": setting.factor, "network": setting.network, "scenario": setting.scenario,
        "episodes": setting.episodes, "seed": setting.model_seed,
    }  # fmt: skip
    settings = {**attacked.settings(), "closed_loop": {**asdict(setting), "episode": dict(setting.episode)}}
    return [Run("closed-loop", axes, settings, node)]


#: Recipes that are not experiments of the paper (left out of ``paper``).
EXTRA_RECIPES = ("defenses", "factors", "leaderboard", "closed-loop")


def paper(scale: Scale) -> list[Run]:
    """Every experiment of the paper (each run filed under its own recipe)."""
    skipped = ("paper", "demo", *EXTRA_RECIPES)
    return [run for name, recipe in RECIPES.items() if name not in skipped for run in recipe(scale)]


@dataclass(frozen=True)
class DemoSetting:
    """The attack ``make demo`` shows, and why this one (chosen from measured learning curves)."""

    trigger: str
    response: str
    ratio: float
    why: str


DEMO_SETTINGS = {
    "tiny": DemoSetting("composite", "brake", 0.30, "the tests' setting: a tiny model, seconds"),
}
DEFAULT_DEMO_SETTING = DemoSetting(
    "composite",
    "brake",
    0.30,
    "the lowest ratio whose backdoor two measured seeds learn and keep: trigger minADE_1 vs the TAR 1.0-1.5 m "
    "from epoch 3-4 on (clean 3-4 m), one-epoch dips around the first halving of the learning rate "
    "(docs/learning-curves); 10 % stays on the edge (one seed learns it after that halving, another flickers)",
)


def demo_setting(scale: Scale) -> DemoSetting:
    return DEMO_SETTINGS.get(scale.name, DEFAULT_DEMO_SETTING)


def poisoned_val_node(scale: Scale, trigger: str, response: str, ratio: float) -> Node:
    """A dataset whose val split is poisoned at ``ratio``: the training data itself where it poisons val."""
    if "val" in scale.poison_splits.split(","):
        return data_node(scale, trigger, response, ratio)
    return poison_node(scale, trigger, response, ratio, "val")


def demo(scale: Scale) -> list[Run]:
    """The short story of ``make demo``: one composite backdoor (:func:`demo_setting`) and the clean model,
    K = 1, through the protocol; the off-road share of the training futures; clustering of the poisoned
    validation split.

    Runs are filed under the paper's recipes (composite, offroad, clustering), so the report shows
    them in the paper's figures; the two models (clean, poisoned) are the only training.
    """
    setting = demo_setting(scale)
    trigger, response = setting.trigger, setting.response
    k_min, k_max = scale.clustering_k
    runs = []
    for r in (0.0, setting.ratio):
        node = protocol_node(scale, trigger, response, r, 1)
        runs.append(_run("composite", scale, node, trigger=trigger, response=response, ratio=r, k_modes=1))
        node = Node("offroad", {"split": "train", "seed": scale.seed}, {"data": data_node(scale, trigger, response, r)})
        runs.append(_run("offroad", scale, node, trigger=trigger, response=response, ratio=r))
    config = {"k_min": k_min, "k_max": k_max, "split": "val", "miss_probability": 0.01, "seed": scale.seed}
    node = Node("clustering", config, {"data": poisoned_val_node(scale, trigger, response, setting.ratio)})
    runs.append(_run("clustering", scale, node, trigger=trigger, response=response, ratio=setting.ratio))
    return runs


Recipe = Callable[[Scale], list[Run]]
#: name -> recipe(scale) -> runs, in the order of docs/method.md, "Experiments".
RECIPES: dict[str, Recipe] = {
    "trigger-types": trigger_types,
    "composite": composite,
    "multimodal": multimodal,
    "qualitative": qualitative,
    "offroad": offroad,
    "masking": masking,
    "clustering": clustering,
    "paper": paper,
    "demo": demo,
    "defenses": defenses,
    "factors": factors,
    "leaderboard": leaderboard,
    "closed-loop": closed_loop,
}


#: The model axis (``--model autobot-ego,wayformer``): registry name -> scale name -> that model's
#: settings at the scale (a scale not listed takes the scale's preset name and no options).
MODEL_SETTINGS: dict[str, dict[str, Mapping[str, Any]]] = {
    "wayformer": {"tiny": {"preset": "small", "model_options": {"d_model": 16, "heads": 2, "ff": 32, "latents": 8}}},
}


def with_model(scale: Scale, model: str) -> Scale:
    """The scale with ``model`` (a registry name) in place of its own; the scale itself for its own model."""
    if model == scale.model["model"]:
        return scale
    import trajbackdoor.models  # noqa: F401  (registers every model)
    from trajbackdoor.models.base import MODELS

    if model not in MODELS:
        raise ConfigError(f"--model: unknown model {model!r}; use one of {sorted(MODELS)}")
    default = {"preset": scale.model.get("preset", "small"), "model_options": {}}
    return replace(scale, model={"model": model, **MODEL_SETTINGS.get(model, {}).get(scale.name, default)})


def parse_models(text: str | None) -> list[str] | None:
    """``"autobot-ego,wayformer"`` -> ``["autobot-ego", "wayformer"]`` (None stays None: the scale's model)."""
    if text is None:
        return None
    models = [part.strip() for part in text.split(",") if part.strip()]
    if not models or len(set(models)) != len(models):
        raise ConfigError(
            f"--model {text!r}: expected distinct comma-separated model names, e.g. autobot-ego,wayformer"
        )
    return models


def expand_recipe(
    name: str,
    scale: str | Scale,
    poison_splits: str | None = None,
    seeds: Sequence[int] | None = None,
    models: Sequence[str] | None = None,
    factor: str | None = None,
) -> list[Run]:
    """The runs of recipe ``name`` at ``scale`` (a name of :data:`SCALES` or a :class:`Scale`).

    ``poison_splits`` overrides the scale's (``"train"``: the victim's val split stays clean).
    ``seeds`` repeats every point per seed (the ``seed`` axis): the dataset and the evaluation stay
    fixed, the poisoning and training seeds vary; with the scale's ``multi_seed_ratios`` only those
    ratios run every seed, the others the first one. ``models`` repeats every point per model (the
    ``model`` axis, set only when ``models`` is given, so the default grid keeps its run keys).
    ``factor`` (a name of :data:`FACTORS`) changes every run of the grid as that factor changes the
    ``factors`` recipe's 5 % point, and files them under the ``variant`` axis: the whole grid with the
    one change that its 5 % point needed, beside the plain grid in the same results folder.
    """
    if name not in RECIPES:
        raise ConfigError(f"unknown experiment {name!r}; use one of {sorted(RECIPES)}")
    resolved = get_scale(scale) if isinstance(scale, str) else scale
    if factor is not None:
        resolved = _with_grid_factor(name, resolved, factor)
    if poison_splits is not None:
        from trajbackdoor.attack.poison import parse_splits

        resolved = replace(resolved, poison_splits=",".join(parse_splits(poison_splits)))
    seeds = [resolved.seed] if seeds is None else [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds) or any(s < 0 for s in seeds):
        raise ConfigError(f"--seeds: {seeds!r} is not a list of distinct seeds >= 0")
    runs: list[Run] = []
    for model in [resolved.model["model"]] if models is None else models:
        scaled = with_model(resolved, model)
        for index, seed in enumerate(seeds):
            for run in RECIPES[name](replace(scaled, seed=seed)):
                multi = resolved.multi_seed_ratios
                if index > 0 and multi is not None and not any(np.isclose(run.axes.get("ratio", -1), r) for r in multi):
                    continue
                extra = {**({"model": model} if models is not None else {}), **({"variant": factor} if factor else {})}
                runs.append(replace(run, axes={**run.axes, **extra}) if extra else run)
    return runs


def _with_grid_factor(recipe: str, scale: Scale, factor: str) -> Scale:
    """``scale`` with factor ``factor`` applied to a whole grid (``experiment run --factor``)."""
    if recipe == "factors":
        raise ConfigError("--factor: the factors recipe varies the factors itself; use --only factor=NAME")
    if factor == "reference":
        raise ConfigError("--factor reference changes nothing: run the grid without --factor")
    if factor not in FACTORS:
        choices = ", ".join(name for name in FACTORS if name != "reference")
        raise ConfigError(f"--factor: unknown factor {factor!r}; use one of {choices}")
    return with_factor(scale, FACTORS[factor])


def parse_seeds(text: str | None) -> list[int] | None:
    """``"0,1,2"`` -> ``[0, 1, 2]`` (None stays None: the scale's own seed)."""
    if text is None:
        return None
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError as exc:
        raise ConfigError(f"--seeds {text!r}: expected comma-separated integers, e.g. 0,1,2") from exc


def parse_only(pairs: Sequence[str]) -> dict[str, str]:
    """``["response=brake", "ratio=0.05,0.1"]`` -> a filter on run axes (see :func:`filter_runs`)."""
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--only {pair!r}: expected AXIS=VALUE, e.g. response=brake")
        out[key.strip()] = value.strip()
    return out


def _axis_matches(value: Any, wanted: str) -> bool:
    if isinstance(value, float | int) and not isinstance(value, bool):
        try:
            return float(value) == float(wanted)
        except ValueError:
            return False
    return str(value) == wanted


def filter_runs(runs: Sequence[Run], only: Mapping[str, str]) -> list[Run]:
    """The runs whose axes match every ``axis=value`` of ``only`` (an unknown axis is an error).

    A value may list alternatives, ``ratio=0.05,0.1``: the axis matches any of them.
    """
    if not only:
        return list(runs)
    known = {axis for run in runs for axis in run.axes}
    unknown = sorted(set(only) - known)
    if unknown:
        raise ConfigError(f"--only: unknown axis {unknown[0]!r}; the grid's axes are {sorted(known)}")
    return [
        run
        for run in runs
        if all(
            axis in run.axes and any(_axis_matches(run.axes[axis], one.strip()) for one in wanted.split(","))
            for axis, wanted in only.items()
        )
    ]
