"""The study's methods: the rows of the paper's tables and the models they evaluate."""

from __future__ import annotations

from dataclasses import dataclass

from causal_act.seeds import ID_SCENE

DR_KS = ("inf", "6", "3", "0")  # the paper's domain-randomization exponents, in its table order
# Causal-ACT with image-site graphs (issue 27; docs/journal/causal_act_image_site.md): the policy's options ...
IMAGE_SITE_OVERRIDES: tuple[tuple[str, object], ...] = (
    ("graph_site", "image"), ("graph_granularity", "token"), ("graph_encoding", "add"), ("graph_p", 0.5))
# ... and its search's: four graphs on each iteration's seed, every bit kept with probability 0.5, g* = the bits
# whose effect is above two standard errors; 5x the study's iterations (250 x 4 = 1,000 episodes at the default
# 50, about 4 minutes on 2 cores: an episode takes about 0.45 s).
IMAGE_SITE_SEARCH: tuple[tuple[str, object], ...] = (
    ("graphs_per_iteration", 4), ("keep_probability", 0.5), ("rule", "lcb:2"), ("iterations_scale", 5))
# Issue 27's round-2 configuration, chosen on development seeds (docs/journal/causal_act_image_site.md): the same
# image-site graphs (every bit kept with probability 0.5), fine-tuned for half the study's steps from the ACT of
# the same seed, searched by the same paired design, g* = the paper's rule 1[w > 0].
FINE_TUNED_SEARCH: tuple[tuple[str, object], ...] = tuple(
    (key, "positive" if key == "rule" else value) for key, value in IMAGE_SITE_SEARCH)
# Round 3, chosen on development seeds (docs/journal/causal_act_image_site.md): a quarter of the study's steps on
# those random graphs from the same seed's ACT, the paired search with the lcb:2 rule (g* = the cells whose effect
# the returns show), then a quarter more on g* itself (every training graph anchored at g*, no other cell kept),
# run under g*.
ANCHORED_OVERRIDES: tuple[tuple[str, object], ...] = (
    *(kv for kv in IMAGE_SITE_OVERRIDES if kv[0] != "graph_p"), ("graph_p", 0.0))
# Round 10, chosen on development seeds (docs/causal_act.md): round 3's stage-1 model searched 3x longer (750 x 4 =
# 3,000 episodes) with lcb:1.5, then round 3's stage 3 on that g* with each of the demonstrations' static objects
# erased in 80% of the training images (`static_erasing`).
WIDE_SEARCH: tuple[tuple[str, object], ...] = (
    ("graphs_per_iteration", 4), ("keep_probability", 0.5), ("rule", "lcb:1.5"), ("iterations_scale", 15))
STATIC_ERASING_OVERRIDES: tuple[tuple[str, object], ...] = (*ANCHORED_OVERRIDES, ("static_erasing", 0.8))
# Issue 44's attribution (docs/suite.md): which part carries which kind of change. Each model below is the shipped
# recipe with one part taken out or swapped: ACT with the erasing and no graph; g* without the erasing; and, in
# place of the searched g*, a fixed graph the model is adapted to (stage 3 on that graph itself, with the erasing):
# random graphs at g*'s density and at 0.5 (ATTRIBUTION_GRAPHS of each a seed), and the demonstration graph.
ERASING_ONLY_OVERRIDES: tuple[tuple[str, object], ...] = (("static_erasing", 0.8),)
ATTRIBUTION_DENSITIES = {"gs": "gstar", "50": "0.5"}  # alias tag -> density: g*'s own (same cell count) or 0.5
DENSITY_LABELS = {"gs": "at g*'s density", "50": "at 0.5"}
ATTRIBUTION_GRAPHS = 3
# Issue 45's budget row: g*'s own search (the same stage-1 model, paired design, lcb:1.5) at a real robot's budget,
# 12 iterations x 4 graphs = 48 episodes (the paper's search took 50), then the same stage 3 on that graph.
BUDGET_SEARCH: tuple[tuple[str, object], ...] = (
    *((k, v) for k, v in WIDE_SEARCH if k != "iterations_scale"), ("iterations", 12))
# Issue 45's no-search candidates, chosen on the development split (docs/journal/issue45.md): one fine-tune from
# ACT (no stage 1, no search) under the demonstration graph, with the static objects erased (0.8) and pasted at
# random places, sizes and colours (0.5); and the same with the training images' brightness jittered (+-50%).
PASTE_OVERRIDES: tuple[tuple[str, object], ...] = (*STATIC_ERASING_OVERRIDES, ("static_paste", 0.5))
PASTE_BRIGHTNESS_OVERRIDES: tuple[tuple[str, object], ...] = (*PASTE_OVERRIDES, ("brightness_jitter", 0.5))
# F + margin (docs/journal/issue45.md): every compact object pasted, its copies' colours kept 0.5 away from what
# the resets place (the cube's), brightness jittered.
PASTE_MARGIN_OVERRIDES: tuple[tuple[str, object], ...] = (*STATIC_ERASING_OVERRIDES, ("static_paste", 1.0),
                                                          ("static_paste_margin", 0.5), ("brightness_jitter", 0.5))


@dataclass(frozen=True)
class ModelSpec:
    """A trained model of the study: which policy, on which scene's demonstrations."""

    key: str
    policy: str
    scene: str
    overrides: tuple[tuple[str, object], ...] = ()  # config fields on top of the preset's (an ablation's change)
    search: tuple[tuple[str, object], ...] = ()  # options of its graph search on top of the authors' (run_search's)
    init_from: str | None = None  # fine-tuned from this model's best checkpoint of the same training seed ...
    steps_fraction: float = 1.0  # ... for this fraction of the study's training steps
    # Every training graph keeps the searched g* of this model (same training seed; `train --graph-anchor`), and
    # the model's searched row runs under that g*.
    anchor_from: str | None = None
    # Not trained: the run of this model, searched with this spec's own search options.
    run_of: str | None = None
    # Every training graph is this fixed graph (made by a `graph` stage: "random:<density>:<i>", i-th random graph
    # of the training seed with round(density x cells) cells kept, density "gstar" = the seed's g* of
    # `anchor_from`'s search; "demo" = the cells where the demonstrations' frames change); its row runs under it.
    anchor: str | None = None


@dataclass(frozen=True)
class MethodSpec:
    """A row of the paper's tables: a model, the graph it is evaluated under, and whether it has an ID column."""

    name: str
    alias: str
    model: str
    graph: str | None = None
    with_id: bool = True
    seeds: tuple[int, ...] | None = None  # only these of the study's training seeds (None: all of them)
    # Rows outside the paper's tables only: the rows this one is read against (paired differences on the
    # training seeds both have, in extras.md).
    compare_to: tuple[str, ...] = ()


MODELS: dict[str, ModelSpec] = {
    "act": ModelSpec("act", "act", ID_SCENE),
    "causal": ModelSpec("causal", "causal-act", ID_SCENE),
    **{f"dr{k}": ModelSpec(f"dr{k}", "act", f"randomized:{k}") for k in DR_KS},
    "mask": ModelSpec("mask", "causal-act", ID_SCENE, overrides=(("graph_encoding", "none"),)),
    # Issue 27's configuration (docs/causal_act.md): the graph blanks image patches, one bit per cell, told to the
    # model by addition; searched with a paired design and the lcb:2 rule.
    "causal_img": ModelSpec("causal_img", "causal-act", ID_SCENE, overrides=IMAGE_SITE_OVERRIDES,
                            search=IMAGE_SITE_SEARCH),
    "causal_ft": ModelSpec("causal_ft", "causal-act", ID_SCENE, overrides=IMAGE_SITE_OVERRIDES,
                           search=FINE_TUNED_SEARCH, init_from="act", steps_fraction=0.5),
    "causal_ft3k": ModelSpec("causal_ft3k", "causal-act", ID_SCENE, overrides=IMAGE_SITE_OVERRIDES,
                             search=IMAGE_SITE_SEARCH, init_from="act", steps_fraction=0.25),
    "causal_anc": ModelSpec("causal_anc", "causal-act", ID_SCENE, overrides=ANCHORED_OVERRIDES,
                            init_from="causal_ft3k", steps_fraction=0.25, anchor_from="causal_ft3k"),
    "causal_wide": ModelSpec("causal_wide", "causal-act", ID_SCENE, search=WIDE_SEARCH, run_of="causal_ft3k"),
    "causal_se": ModelSpec("causal_se", "causal-act", ID_SCENE, overrides=STATIC_ERASING_OVERRIDES,
                           init_from="causal_ft3k", steps_fraction=0.25, anchor_from="causal_wide"),
    # Issue 44's attribution
    "act_se": ModelSpec("act_se", "act", ID_SCENE, overrides=ERASING_ONLY_OVERRIDES, init_from="act",
                        steps_fraction=0.25),
    "causal_gstar": ModelSpec("causal_gstar", "causal-act", ID_SCENE, overrides=ANCHORED_OVERRIDES,
                              init_from="causal_ft3k", steps_fraction=0.25, anchor_from="causal_wide"),
    **{f"causal_rnd{tag}_{i}": ModelSpec(f"causal_rnd{tag}_{i}", "causal-act", ID_SCENE,
                                         overrides=STATIC_ERASING_OVERRIDES, init_from="causal_ft3k",
                                         steps_fraction=0.25, anchor=f"random:{density}:{i}",
                                         anchor_from="causal_wide" if density == "gstar" else None)
       for tag, density in ATTRIBUTION_DENSITIES.items() for i in range(ATTRIBUTION_GRAPHS)},
    "causal_demo": ModelSpec("causal_demo", "causal-act", ID_SCENE, overrides=STATIC_ERASING_OVERRIDES,
                             init_from="causal_ft3k", steps_fraction=0.25, anchor="demo"),
    # Issue 45's budget row
    "causal_s48": ModelSpec("causal_s48", "causal-act", ID_SCENE, search=BUDGET_SEARCH, run_of="causal_ft3k"),
    "causal_s48se": ModelSpec("causal_s48se", "causal-act", ID_SCENE, overrides=STATIC_ERASING_OVERRIDES,
                              init_from="causal_ft3k", steps_fraction=0.25, anchor_from="causal_s48"),
    # Issue 45's no-search candidates
    "causal_dp": ModelSpec("causal_dp", "causal-act", ID_SCENE, overrides=PASTE_OVERRIDES, init_from="act",
                           steps_fraction=0.25, anchor="demo"),
    "causal_dpb": ModelSpec("causal_dpb", "causal-act", ID_SCENE, overrides=PASTE_BRIGHTNESS_OVERRIDES,
                            init_from="act", steps_fraction=0.25, anchor="demo"),
    "causal_dpbm": ModelSpec("causal_dpbm", "causal-act", ID_SCENE, overrides=PASTE_MARGIN_OVERRIDES,
                             init_from="act", steps_fraction=0.25, anchor="demo"),
    # ... trained longer: 4,500 steps instead of 3,000 (issue 45's G, docs/journal/issue45.md)
    "causal_dpbml": ModelSpec("causal_dpbml", "causal-act", ID_SCENE, overrides=PASTE_MARGIN_OVERRIDES,
                              init_from="act", steps_fraction=0.375, anchor="demo"),
}
METHODS: tuple[MethodSpec, ...] = (  # the paper's rows, in its table order
    MethodSpec("ACT", "act", "act"),
    MethodSpec("Causal-ACT", "causal", "causal", graph="best"),
    *(MethodSpec(f"ACT + DR (k={k})", f"dr{k}", f"dr{k}") for k in DR_KS),
    MethodSpec("Causal-ACT (random graph)", "random", "causal", graph="random", with_id=False),
    MethodSpec("Causal-ACT (full graph)", "full", "causal", graph="full", with_id=False),
)
# Rows outside the paper's tables, run only when asked for (`reproduce --only mask`), written to extras.md:
# is it the masking or the conditioning? Causal-ACT whose graph only masks the features (seed 0), read against
# Causal-ACT (what conditioning on the graph adds to masking) and ACT (what masking adds to ACT).
EXTRA_METHODS: tuple[MethodSpec, ...] = (
    MethodSpec("Causal-ACT (masking only)", "mask", "mask", graph="best", seeds=(0,),
               compare_to=("Causal-ACT", "ACT")),
    # Issue 27's configuration, its three rows beside the paper's (`reproduce --only img random_img full_img`).
    MethodSpec("Causal-ACT, image site (searched graph)", "img", "causal_img", graph="best",
               compare_to=("Causal-ACT", "ACT", "ACT + DR (k=0)")),
    MethodSpec("Causal-ACT, image site (random graph)", "random_img", "causal_img", graph="random", with_id=False,
               compare_to=("Causal-ACT (random graph)",)),
    MethodSpec("Causal-ACT, image site (full graph)", "full_img", "causal_img", graph="full", with_id=False,
               compare_to=("Causal-ACT (full graph)",)),
    # Round 2, the configuration chosen on development seeds (`reproduce --only ft random_ft full_ft`).
    MethodSpec("Causal-ACT, image site from ACT (searched graph)", "ft", "causal_ft", graph="best",
               compare_to=("Causal-ACT", "ACT", "ACT + DR (k=0)")),
    MethodSpec("Causal-ACT, image site from ACT (random graph)", "random_ft", "causal_ft", graph="random",
               with_id=False, compare_to=("Causal-ACT (random graph)",)),
    MethodSpec("Causal-ACT, image site from ACT (full graph)", "full_ft", "causal_ft", graph="full", with_id=False,
               compare_to=("Causal-ACT (full graph)",)),
    # Round 3: adapted to its searched graph (`reproduce --only anc random_anc full_anc`). Its random graphs are
    # those the search chose among: the random-graph model it was searched on (round 3's first stage), under
    # graphs of its training distribution; the adapted model itself was trained on g* alone.
    MethodSpec("Causal-ACT, adapted to g* (searched graph)", "anc", "causal_anc", graph="best",
               compare_to=("Causal-ACT", "ACT", "ACT + DR (k=0)")),
    MethodSpec("Causal-ACT, adapted to g* (random graph)", "random_anc", "causal_ft3k", graph="random",
               with_id=False, compare_to=("Causal-ACT (random graph)",)),
    MethodSpec("Causal-ACT, adapted to g* (full graph)", "full_anc", "causal_anc", graph="full", with_id=False,
               compare_to=("Causal-ACT (full graph)",)),
    # Round 10: static objects erased (`reproduce --only se full_se`). Its random-graph row is round 3's
    # (`random_anc`): the same stage-1 models, whose random graphs its search chose among.
    MethodSpec("Causal-ACT, static objects erased (searched graph)", "se", "causal_se", graph="best",
               compare_to=("Causal-ACT", "ACT", "ACT + DR (k=0)")),
    MethodSpec("Causal-ACT, static objects erased (full graph)", "full_se", "causal_se", graph="full",
               with_id=False, compare_to=("Causal-ACT (full graph)",)),
    # Issue 44's attribution rows (`reproduce --suite`): the shipped recipe (`se`) with one part out or swapped.
    MethodSpec("ACT + static erasing (no graph)", "act_se", "act_se", compare_to=("ACT",)),
    MethodSpec("Causal-ACT, adapted to g*, no erasing", "gstar", "causal_gstar", graph="best",
               compare_to=("Causal-ACT, static objects erased (searched graph)",)),
    *(MethodSpec(f"Causal-ACT, adapted to random graph {i} ({DENSITY_LABELS[tag]}) + erasing", f"rnd{tag}_{i}",
                 f"causal_rnd{tag}_{i}", graph="best",
                 compare_to=("Causal-ACT, static objects erased (searched graph)",))
      for tag in ATTRIBUTION_DENSITIES for i in range(ATTRIBUTION_GRAPHS)),
    MethodSpec("Causal-ACT, demonstration graph + erasing", "demo", "causal_demo", graph="best",
               compare_to=("Causal-ACT, static objects erased (searched graph)",)),
    MethodSpec("Causal-ACT, a 48-episode search + erasing", "s48", "causal_s48se", graph="best",
               compare_to=("Causal-ACT, static objects erased (searched graph)",)),
    # Issue 45's no-search candidates: ACT fine-tuned once under the demonstration graph.
    MethodSpec("Causal-ACT from ACT, demonstration graph + erasing + pasting", "dp", "causal_dp", graph="best",
               compare_to=("Causal-ACT, static objects erased (searched graph)",)),
    MethodSpec("Causal-ACT from ACT, demonstration graph + erasing + pasting + brightness", "dpb", "causal_dpb",
               graph="best", compare_to=("Causal-ACT, static objects erased (searched graph)",)),
    MethodSpec("Causal-ACT from ACT, demonstration graph + erasing + every object pasted away from the cube's "
               "colours + brightness", "dpbm", "causal_dpbm", graph="best",
               compare_to=("Causal-ACT, static objects erased (searched graph)",)),
    MethodSpec("Causal-ACT from ACT, demonstration graph + erasing + every object pasted away from the cube's "
               "colours + brightness, 4,500 steps", "dpbml", "causal_dpbml", graph="best",
               compare_to=("Causal-ACT, static objects erased (searched graph)",)),
)
# The rows `reproduce --suite` runs by default: ACT, the shipped configuration and its attribution rows; each on
# the ID scene, `clean` and every shift of the suite's final split (suite.json, suite.md).
SUITE_ROWS = ("act", "act_se", "gstar", "se",
              *(f"rnd{tag}_{i}" for tag in ATTRIBUTION_DENSITIES for i in range(ATTRIBUTION_GRAPHS)), "demo", "s48",
              "dp", "dpb", "dpbm", "dpbml")
# Rows pooled in the suite's table: the random graphs of one density, ATTRIBUTION_GRAPHS a seed.
SUITE_GROUPS = {f"Causal-ACT, random graphs {DENSITY_LABELS[tag]} + erasing ({ATTRIBUTION_GRAPHS} a seed)":
                tuple(f"rnd{tag}_{i}" for i in range(ATTRIBUTION_GRAPHS)) for tag in ATTRIBUTION_DENSITIES}
ALL_METHODS = METHODS + EXTRA_METHODS
# The order the study runs its rows in (the tables keep the paper's): the headline first, ACT and Causal-ACT
# with the rows that only re-evaluate Causal-ACT's models, then the ends of the DR sweep, then its middle; the
# suite's rows that do not wait for the long search first (the cheap-search and no-search graphs of issue 45, one
# random graph of each density), so that a session cut short leaves whole rows.
RUN_ORDER = ("act", "causal", "random", "full", "dr0", "drinf", "dr6", "dr3", "mask", "img", "random_img", "full_img",
             "ft", "random_ft", "full_ft", "anc", "random_anc", "full_anc", "se", "full_se", "act_se", "dpb", "dp",
             "dpbm", "dpbml", "s48", "demo", "rnd50_0", "gstar", "rndgs_0", "rnd50_1", "rnd50_2", "rndgs_1", "rndgs_2")
TABLE1_METHODS = ("ACT", "Causal-ACT")
METHOD_NAMES = tuple(m.name for m in METHODS)
EXTRA_METHOD_NAMES = tuple(m.name for m in EXTRA_METHODS)
assert sorted(RUN_ORDER) == sorted(m.alias for m in ALL_METHODS), "RUN_ORDER must list every method's alias once"


@dataclass(frozen=True)
class Configuration:
    """One configuration of Causal-ACT in the study: the rows of its searched g*, its random graphs and its full
    graph, which the paper's findings, the search-vs-random table and issue 27's targets are read on."""

    searched: MethodSpec
    random: MethodSpec
    full: MethodSpec
    stem: str  # file stem of its search-vs-random table


def search_model(model: str) -> str:
    """The model whose search found ``model``'s g*: itself, or the one it was adapted to (``anchor_from``)."""
    return MODELS[model].anchor_from or model


def method_by_name(text: str) -> MethodSpec:
    """A method by its paper name or short alias (case-insensitive); ValueError naming the valid ones."""
    for m in ALL_METHODS:
        if text.lower() in (m.name.lower(), m.alias):
            return m
    valid = ", ".join(f"{m.alias} ({m.name!r})" for m in ALL_METHODS)
    raise ValueError(f"unknown method {text!r}; one of {valid}")


@dataclass(frozen=True)
class Recipe:
    """The way from demonstrations to a robust policy that the project recommends (`causal-act robust`): a row of
    the study, whose model is made by the stages the study plans for it (its trainings, fine-tunings and
    searches, `plan.plan_stages`) and which runs under that row's graph."""

    method: str  # the row's alias
    summary: str  # one line for the command's help and the model card

    @property
    def row(self) -> MethodSpec:
        return method_by_name(self.method)

    @property
    def model(self) -> ModelSpec:
        return MODELS[self.row.model]


# Issue 45's development choice (docs/journal/issue45.md, rules fixed before the results): ACT, then one fine-tune
# from it (4,500 steps, 0.375 of its own) under the demonstration graph (the cells where the demonstrations' frames
# change; no rollout, no search), the static objects erased, every compact one pasted at random places, sizes and
# colours kept away from the cube's, and the light's brightness jittered: variant G, the best development variant
# on every scene of the suite's development split. Measured end to end at 1.43x ACT's training (docs/causal_act.md),
# within the 1.5x once the pasting's step was made cheap (session 32); `dp` (the previous choice, 3,000
# steps, half the objects pasted, 1.36x) and issue 27's `se` stay one option away; the suite rows report all three.
RECOMMENDED = Recipe("dpbml", "ACT, then Causal-ACT fine-tuned once from it (4,500 steps) under the demonstrations' "
                              "graph (the image cells where their frames change; no search) with static objects "
                              "erased, every one pasted away from the cube's colours, and brightness jitter")
# `causal-act robust --recipe ROW`: the recommended one; issue 45's previous choice `dp`; and issue 27's (the
# shipped models/causal-act-cpu: ACT; stage 1 on random image-site graphs from it; the wide paired search, 3,000
# episodes, lcb:1.5; stage 3 on g* with static objects erased).
RECIPES = {r.method: r for r in (
    RECOMMENDED,
    Recipe("dp", "ACT, then Causal-ACT fine-tuned once from it (3,000 steps) under the demonstrations' graph with "
                 "static objects erased and half of them pasted (issue 45's first choice)"),
    Recipe("se", "ACT, then Causal-ACT fine-tuned from it on random image-site graphs, its graph searched (3,000 "
                 "paired episodes, lcb:1.5), then fine-tuned on g* with static objects erased (issue 27's)"))}


CONFIGURATIONS: tuple[Configuration, ...] = tuple(
    Configuration(method_by_name(best), method_by_name(random), method_by_name(full), stem)
    for best, random, full, stem in (("causal", "random", "full", "search_vs_random"),
                                     ("img", "random_img", "full_img", "search_vs_random_img"),
                                     ("ft", "random_ft", "full_ft", "search_vs_random_ft"),
                                     ("anc", "random_anc", "full_anc", "search_vs_random_anc"),
                                     ("se", "random_anc", "full_se", "search_vs_random_se")))
PAPER_CONFIGURATION = CONFIGURATIONS[0]
