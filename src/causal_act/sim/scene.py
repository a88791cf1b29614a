"""Scenes: what is on the table besides the red cube.

A scene is either a fixed list of distractors (``clean``, ``distractors`` or a user's JSON file) or a
domain-randomization recipe (``randomized:K``, or a scene file's ``randomize`` block) that draws the distractors
anew from each reset seed. Distractors are visual-only by default (no contacts); ``physical`` makes them
collidable obstacles fixed to the table.

Besides the distractors (their shape, size, colour and placement), a scene sets the factors robot benchmarks
perturb (The Colosseum's families): the table's colour or texture (``table``), the lights' intensity and
direction (``lighting``) and a small offset of the top camera (``camera``). A factor left out is gym-aloha's
look, untouched, so the frozen scenes render bit-for-bit as before (docs/task.md, "Scene factors").
"""

from __future__ import annotations

import colorsys
import dataclasses
import functools
import hashlib
import json
import math
import re
import warnings
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

from causal_act.sim.constants import CUBE_HALF_SIZE, CUBE_X_RANGE, CUBE_Y_RANGE, TABLE_X_RANGE, TABLE_Y_RANGE

MAX_RANDOM_DISTRACTORS = 6

# Where distractor centres may go. The band |y - 0.5| < 0.2 holds the target's sampling square (with the
# open fingers' reach around it) and everything both arms sweep at table height, so distractors live in
# two strips in front of and behind it, inside the table and the top camera's view.
ALLOWED_REGIONS: tuple[tuple[tuple[float, float], tuple[float, float]], ...] = (
    ((-0.35, 0.40), (0.25, 0.30)),  # strip nearer the camera's bottom edge
    ((-0.35, 0.40), (0.70, 0.85)),  # strip behind the target square
)
# Beside the target's sampling square: the table within 12 cm of the square's footprint, where the right arm works
# (objects there are inside the cells a graph over the workspace keeps). Scene files may place objects there (a
# deliberate shift, said by a SceneWarning); `randomize.region = "near"` draws them there.
NEAR_REGION: tuple[tuple[float, float], tuple[float, float]] = ((-0.14, 0.34), (0.26, 0.74))
# Where the robot stands: the two arms' bases and shoulders at the table's ends (|x| >= 0.38 around y = 0.5);
# `randomize.region = "table"` keeps objects out of these and of the target's square.
ARM_BASES: tuple[tuple[tuple[float, float], tuple[float, float]], ...] = (
    ((-0.61, -0.38), (0.36, 0.64)), ((0.38, 0.61), (0.36, 0.64)))
MIN_GAP = 0.01  # metres of free table between any two cubes
MIN_HUE_DISTANCE_FROM_RED = 60.0  # degrees
MAX_DISTRACTOR_SIZE = 0.2  # metres (edge length)


SHAPES = ("box", "cylinder", "sphere")  # a distractor's shape; its `size` is the edge, diameter and height
TABLE_TEXTURES = ("none", "checker", "noise")  # `none`: a plain colour over gym-aloha's table mesh
TABLE_RGBA = (0.2, 0.2, 0.2, 1.0)  # gym-aloha's table colour
MAX_CAMERA_OFFSET = 0.1  # metres per axis: a small pose offset, the camera still aimed at the table
LIGHT_INTENSITY_RANGE = (0.1, 3.0)  # a factor on every light's brightness (gym-aloha's = 1)


class SceneWarning(UserWarning):
    """A scene file breaks a rule the built-in scenes follow: allowed (a deliberate shift), but said."""


@dataclass(frozen=True)
class Distractor:
    pos: tuple[float, float]  # centre on the table (x, y), metres
    size: float = 2 * CUBE_HALF_SIZE  # edge length (box), diameter and height (cylinder, sphere), metres
    rgba: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)
    shape: str = "box"  # one of SHAPES

    @property
    def half_size(self) -> float:
        return self.size / 2

    def to_dict(self) -> dict:
        d = {"pos": list(self.pos), "size": self.size, "rgba": list(self.rgba)}
        if self.shape != "box":  # the frozen scenes' records stay as they were
            d["shape"] = self.shape
        return d


@dataclass(frozen=True)
class TableLook:
    """The table top: a plain colour (`texture` none), or a checker or noise texture in that colour and its
    darker shade."""

    rgba: tuple[float, float, float, float] = TABLE_RGBA
    texture: str = "none"  # one of TABLE_TEXTURES

    def to_dict(self) -> dict:
        return {"rgba": list(self.rgba), "texture": self.texture}


@dataclass(frozen=True)
class Lighting:
    """gym-aloha's three directional lights and the headlight, scaled in brightness and turned about the
    vertical axis."""

    intensity: float = 1.0  # a factor on every light's diffuse, specular and ambient colour
    azimuth_deg: float = 0.0  # the directional lights' directions turned about z, degrees

    def to_dict(self) -> dict:
        return {"intensity": self.intensity, "azimuth_deg": self.azimuth_deg}


@dataclass(frozen=True)
class CameraOffset:
    """The top camera moved by a few centimetres; it keeps aiming at the table (gym-aloha's `targetbody`)."""

    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # metres added to the camera's position

    def to_dict(self) -> dict:
        return {"pos": list(self.pos)}


@dataclass(frozen=True)
class Look:
    """One episode's table, lights and camera (None: gym-aloha's, untouched)."""

    table: TableLook | None = None
    lighting: Lighting | None = None
    camera: CameraOffset | None = None


@dataclass(frozen=True)
class Randomization:
    """How a randomized scene draws an episode from its reset seed. The defaults are `randomized:K`'s draw
    (1..6 cubes of 4 cm, P(i) ~ i^K, saturated colours at least 60 degrees of hue from red, in the two strips),
    and a draw with the defaults takes the same random numbers as before these factors existed."""

    k: float = math.inf  # count exponent: P(i) ~ i^k for i = 1..max_count
    max_count: int = MAX_RANDOM_DISTRACTORS
    shapes: tuple[str, ...] = ("box",)
    size: tuple[float, float] | None = None  # (lo, hi) edge / diameter in metres; None: 4 cm
    colors: str = "saturated"  # "saturated" (>= 60 degrees of hue from red), "achromatic" (white to black), "any"
    region: str = "strips"  # "strips" (the built-in scenes'), "near" (beside the square), "table" (anywhere free)
    table: bool = False  # a random table colour and texture each episode
    lighting: bool = False  # a random light intensity (0.5-1.5) and azimuth each episode
    camera: float = 0.0  # a random camera offset, uniform in +-camera metres per axis

    def to_dict(self) -> dict:
        return {"k": _k_to_json(self.k), "max_count": self.max_count, "shapes": list(self.shapes),
                "size": None if self.size is None else list(self.size), "colors": self.colors,
                "region": self.region, "table": self.table, "lighting": self.lighting, "camera": self.camera}

    @property
    def is_default_k(self) -> bool:
        """Only the count exponent differs from `randomized:K`'s recipe."""
        return replace(self, k=math.inf) == Randomization()


@dataclass(frozen=True)
class SceneIdentity:
    """What tells a scene apart for the results made in it (`Scene.identity`, computed once per scene)."""

    content_key: str  # `scene_content_key`: what it puts in the world (the OOD log's and a summary's scene check)
    settings: dict | str  # what a run's settings key holds of it: by content, not name (`Scene.identity`)


@dataclass(frozen=True)
class Scene:
    name: str
    distractors: tuple[Distractor, ...] = ()
    randomize_k: float | None = None  # set for randomized scenes; math.inf means always max_count distractors
    physical: bool = False
    description: str = ""
    extra: dict = field(default_factory=dict, compare=False)
    table: TableLook | None = None  # None: gym-aloha's table
    lighting: Lighting | None = None  # None: gym-aloha's lights
    camera: CameraOffset | None = None  # None: gym-aloha's top camera
    randomization: Randomization | None = None  # a randomized scene's recipe (randomize_k is its k)

    def __post_init__(self):
        if self.randomize_k is not None and self.randomization is None:
            object.__setattr__(self, "randomization", Randomization(k=self.randomize_k))
        if self.randomization is not None and self.randomize_k != self.randomization.k:
            object.__setattr__(self, "randomize_k", self.randomization.k)

    @property
    def is_randomized(self) -> bool:
        return self.randomization is not None

    @property
    def num_slots(self) -> int:
        """Distractor bodies the compiled model needs."""
        return self.randomization.max_count if self.is_randomized else len(self.distractors)

    @property
    def needs_table_texture(self) -> bool:
        """Does the compiled model need the textured table cloths (a textured table, fixed or drawn)?"""
        return ((self.table is not None and self.table.texture != "none")
                or (self.randomization is not None and self.randomization.table))

    def sample_distractors(self, rng: np.random.Generator) -> tuple[Distractor, ...]:
        """The distractors of one episode (fixed scenes ignore rng)."""
        if not self.is_randomized:
            return self.distractors
        return sample_random_distractors(rng, self.randomization)

    def sample_look(self, rng: np.random.Generator) -> Look:
        """The table, lights and camera of one episode: the scene's own, or drawn (after the distractors, from
        the same stream, so that the distractors of a seed do not depend on whether the look is drawn)."""
        r = self.randomization
        table, lighting, camera = self.table, self.lighting, self.camera
        if r is not None and r.table:
            texture = TABLE_TEXTURES[int(rng.integers(len(TABLE_TEXTURES)))]
            table = TableLook(rgba=_random_rgba(rng, "any"), texture=texture)
        if r is not None and r.lighting:
            lighting = Lighting(intensity=float(rng.uniform(0.5, 1.5)), azimuth_deg=float(rng.uniform(-180, 180)))
        if r is not None and r.camera > 0:
            camera = CameraOffset(pos=tuple(float(v) for v in rng.uniform(-r.camera, r.camera, size=3)))
        return Look(table, lighting, camera)

    @functools.cached_property
    def identity(self) -> SceneIdentity:
        """The scene by its content, computed once: its `scene_content_key`, and what a run's settings key holds of
        it. A scene with a built-in scene's content (whatever its file calls it) is keyed by that scene's
        `to_dict()` (the keys of the evaluations written before issue 48, which so still resume), randomized:K by
        its own (a canonical name no file can take); any other scene by its content key."""
        content_key = scene_content_key(self)
        builtin = builtin_scene_of(self)
        settings = load_scene(builtin).to_dict() if builtin is not None \
            else self.to_dict() if self.is_randomized else content_key
        return SceneIdentity(content_key, settings)

    def tag(self, spec: "str | Path | None" = None) -> str:
        """The scene as part of a file or folder name (`scene_tag`); `spec`: what it was loaded from (a scene
        file's stem names it), by default its name."""
        return scene_tag(self.name if spec is None else spec, self)

    def with_physical(self, physical: bool) -> "Scene":
        return replace(self, physical=physical)

    def to_dict(self) -> dict:
        """JSON-able description, stored with every dataset and result. A factor left at gym-aloha's look adds
        no key, so the frozen scenes' records (and what was compared against them) stay as they were."""
        d = {
            "name": self.name,
            "description": self.description,
            "physical": self.physical,
            "randomize_k": None if self.randomize_k is None else _k_to_json(self.randomize_k),
            "distractors": [distractor.to_dict() for distractor in self.distractors],
        }
        for key in ("table", "lighting", "camera"):
            if getattr(self, key) is not None:
                d[key] = getattr(self, key).to_dict()
        if self.randomization is not None and not self.randomization.is_default_k:
            d["randomize"] = self.randomization.to_dict()
        return d


# ----------------------------------------------------------------------------------------------------------
# Domain randomization


def count_probabilities(k: float) -> np.ndarray:
    """P(i) = i^k / sum_j j^k for i = 1..6 (k = inf puts all mass on 6)."""
    counts = np.arange(1, MAX_RANDOM_DISTRACTORS + 1, dtype=np.float64)
    if math.isinf(k):
        p = np.zeros(MAX_RANDOM_DISTRACTORS)
        p[-1] = 1.0
        return p
    weights = counts**k
    return weights / weights.sum()


def random_distractor_color(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A saturated color at least 60 degrees of hue away from the target's red."""
    hue = rng.uniform(MIN_HUE_DISTANCE_FROM_RED, 360.0 - MIN_HUE_DISTANCE_FROM_RED) / 360.0
    r, g, b = colorsys.hsv_to_rgb(hue, rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0))
    return (float(r), float(g), float(b), 1.0)


def _random_rgba(rng: np.random.Generator, colors: str) -> tuple[float, float, float, float]:
    """A colour of a `Randomization.colors` family."""
    if colors == "saturated":
        return random_distractor_color(rng)
    if colors == "achromatic":
        v = float(rng.uniform(0.05, 1.0))
        return (v, v, v, 1.0)
    r, g, b = (float(v) for v in rng.uniform(0.0, 1.0, size=3))
    return (r, g, b, 1.0)


def count_probabilities_up_to(k: float, max_count: int) -> np.ndarray:
    """P(i) ~ i^k for i = 1..max_count (k = inf: always max_count)."""
    if max_count == MAX_RANDOM_DISTRACTORS:
        return count_probabilities(k)
    counts = np.arange(1, max_count + 1, dtype=np.float64)
    if math.isinf(k):
        return (counts == max_count).astype(np.float64)
    return counts**k / (counts**k).sum()


def _region_boxes(region: str) -> tuple[tuple[tuple[float, float], tuple[float, float]], ...]:
    if region == "strips":
        return ALLOWED_REGIONS
    if region == "near":
        return (NEAR_REGION,)
    return ((TABLE_X_RANGE, TABLE_Y_RANGE),)


def sample_random_distractors(rng: np.random.Generator, recipe: "Randomization | float") -> tuple[Distractor, ...]:
    """One episode's distractors. A float is `randomized:K`'s K. Candidates are drawn until they fit (no overlap,
    and for `near` / `table` clear of the target's square and, for `table`, of the arms' bases)."""
    r = recipe if isinstance(recipe, Randomization) else Randomization(k=recipe)
    n = int(rng.choice(np.arange(1, r.max_count + 1), p=count_probabilities_up_to(r.k, r.max_count)))
    placed: list[Distractor] = []
    boxes = _region_boxes(r.region)
    areas = np.array([(x[1] - x[0]) * (y[1] - y[0]) for x, y in boxes])
    for _ in range(100_000):  # rejection sampling; every region holds far more than max_count objects
        if len(placed) == n:
            return tuple(placed)
        (x_lo, x_hi), (y_lo, y_hi) = boxes[rng.choice(len(areas), p=areas / areas.sum())]
        pos = (float(rng.uniform(x_lo, x_hi)), float(rng.uniform(y_lo, y_hi)))
        rgba = _random_rgba(rng, r.colors)
        shape = r.shapes[int(rng.integers(len(r.shapes)))] if len(r.shapes) > 1 else r.shapes[0]
        size = 2 * CUBE_HALF_SIZE if r.size is None else float(rng.uniform(*r.size))
        candidate = Distractor(pos=pos, size=size, rgba=rgba, shape=shape)
        if r.region != "strips" and (overlaps_target_area(candidate) or not on_table(candidate)
                                     or (r.region == "table" and on_arm_base(candidate))):
            continue
        if not any(boxes_overlap(candidate, other) for other in placed):
            placed.append(candidate)
    raise RuntimeError(f"could not place {n} distractors in region {r.region!r} (sizes {r.size}): "
                       "make them smaller or fewer")


# ----------------------------------------------------------------------------------------------------------
# Geometry checks shared by the sampler, the scene-file validator and the tests


def boxes_overlap(a: Distractor, b: Distractor, gap: float = MIN_GAP) -> bool:
    reach = a.half_size + b.half_size + gap
    return abs(a.pos[0] - b.pos[0]) < reach and abs(a.pos[1] - b.pos[1]) < reach


def overlaps_target_area(d: Distractor) -> bool:
    """Does the distractor touch the square the target cube's footprint can cover?"""
    reach = d.half_size + CUBE_HALF_SIZE
    return (
        CUBE_X_RANGE[0] - reach < d.pos[0] < CUBE_X_RANGE[1] + reach
        and CUBE_Y_RANGE[0] - reach < d.pos[1] < CUBE_Y_RANGE[1] + reach
    )


def on_arm_base(d: Distractor) -> bool:
    """Does the distractor's footprint touch where an arm stands (ARM_BASES)?"""
    return any(x0 - d.half_size < d.pos[0] < x1 + d.half_size and y0 - d.half_size < d.pos[1] < y1 + d.half_size
               for (x0, x1), (y0, y1) in ARM_BASES)


def in_allowed_region(d: Distractor) -> bool:
    return any(x0 <= d.pos[0] <= x1 and y0 <= d.pos[1] <= y1 for (x0, x1), (y0, y1) in ALLOWED_REGIONS)


def on_table(d: Distractor) -> bool:
    """Does the distractor's whole footprint rest on the table top?"""
    return (TABLE_X_RANGE[0] <= d.pos[0] - d.half_size and d.pos[0] + d.half_size <= TABLE_X_RANGE[1]
            and TABLE_Y_RANGE[0] <= d.pos[1] - d.half_size and d.pos[1] + d.half_size <= TABLE_Y_RANGE[1])


def hue_distance_from_red(rgba) -> float:
    hue, _, _ = colorsys.rgb_to_hsv(*rgba[:3])
    degrees = hue * 360.0
    return min(degrees, 360.0 - degrees)


# ----------------------------------------------------------------------------------------------------------
# Loading


BUILTIN_SCENES = ("clean", "distractors", "distractors-front")
# The shift suite's frozen scene files (causal_act/sim/suite.py writes them): loaded by name, suite-<split>-<shift>.
SUITE_PACKAGE = "causal_act.scenes.suite"
SUITE_PREFIX = "suite-"
_SCENE_KEYS = {"name", "description", "physical", "distractors", "table", "lighting", "camera", "randomize"}
_DISTRACTOR_KEYS = {"pos", "size", "color", "rgba", "shape"}
_TABLE_KEYS = {"color", "texture"}
_LIGHTING_KEYS = {"intensity", "azimuth_deg"}
_CAMERA_KEYS = {"offset"}
_RANDOMIZE_KEYS = {"k", "max_count", "shapes", "size", "colors", "region", "table", "lighting", "camera"}
RANDOM_COLORS = ("saturated", "achromatic", "any")
RANDOM_REGIONS = ("strips", "near", "table")


_UNSAFE_PATH_CHARS = re.compile(r"[^A-Za-z0-9._+-]+")
MAX_TAG_LENGTH = 64


def safe_path_component(name: str) -> str:
    """``name`` as one safe file or folder name: any run of characters other than letters, digits and ``._+-``
    becomes ``_`` (so no ``/``, ``..`` or control character survives), no leading dot, at most 64 characters,
    never empty; a name that had to change gets 8 hex digits of its SHA-256, so that two names stay apart."""
    safe = _UNSAFE_PATH_CHARS.sub("_", name).lstrip(".")[:MAX_TAG_LENGTH] or "scene"
    if safe != name:
        safe += "-" + hashlib.sha256(name.encode()).hexdigest()[:8]
    return safe


def scene_content_key(scene: "Scene | dict") -> str:
    """16 hex digits of the SHA-256 of what a scene puts in the world: `Scene.to_dict()` (or such a dict, as
    stored in a summary) without its ``name`` and ``description``, so that scenes are told apart by content: a
    file with the layout of ``clean`` under another name is ``clean``, a file named ``distractors`` with another
    layout is not. ``physical`` only changes distractors, so a scene without any drops it."""
    content = {k: v for k, v in (scene.to_dict() if isinstance(scene, Scene) else dict(scene)).items()
               if k not in ("name", "description")}
    if not content.get("distractors") and content.get("randomize_k") is None:
        content.pop("physical", None)
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]


@functools.cache
def _builtin_content_keys() -> dict[str, str]:
    return {scene_content_key(load_scene(name)): name for name in reversed(BUILTIN_SCENES)}


def builtin_scene_of(scene: Scene) -> str | None:
    """The built-in scene whose content `scene` has (whatever it is called), else None."""
    return _builtin_content_keys().get(scene_content_key(scene))


def scene_tag(spec: "str | Path", scene: Scene | None = None) -> str:
    """A scene as part of a file or folder name: a scene file's stem, else its name with ':' as '_'
    (randomized:3 -> randomized_3); the name of the loaded `scene` when given (its canonical spelling). Always one
    safe path component (`safe_path_component`): a scene's name comes from a user's file. With `scene` given, a
    tag that is a built-in scene's or randomized:K's but names another content gets its `scene_content_key`'s
    first 8 digits, so that it never shares that scene's folders (``physical`` aside: a command's flag)."""
    text = str(spec)
    if text.endswith((".json", ".JSON")) or (scene is None and Path(text).is_file()):
        tag = Path(text).stem
    else:
        tag = (scene.name if scene is not None else text).replace(":", "_")
    tag = safe_path_component(tag)
    if scene is not None:
        reference = None
        if tag in BUILTIN_SCENES:
            reference = load_scene(tag)
        elif tag.startswith("randomized_"):
            try:
                reference = _randomized_scene("randomized:" + tag.split("_", 1)[1])
            except ValueError:
                reference = None
        layout = dataclasses.replace(scene, physical=False)  # --physical is the command's, not the layout's
        if reference is not None and scene_content_key(reference) != scene_content_key(layout):
            tag += "-" + scene_content_key(layout)[:8]
    return tag


def load_scene(spec: "str | Path | Scene", physical: bool | None = None) -> Scene:
    """``clean`` | ``distractors`` | ``randomized:K`` (K a number or ``inf``) | path to a JSON scene file."""
    if isinstance(spec, Scene):
        scene = spec
    else:
        text = str(spec)
        if text.startswith("randomized:"):
            scene = _randomized_scene(text)
        elif text in BUILTIN_SCENES:
            with resources.files("causal_act.scenes").joinpath(f"{text}.json").open() as f:
                scene = scene_from_dict(json.load(f), source=f"built-in scene '{text}'", strict=True)
        elif text.startswith(SUITE_PREFIX) and resources.files(SUITE_PACKAGE).joinpath(f"{text}.json").is_file():
            with warnings.catch_warnings():  # the suite's shifts break the built-in rules on purpose
                warnings.simplefilter("ignore", SceneWarning)
                data = json.loads(resources.files(SUITE_PACKAGE).joinpath(f"{text}.json").read_text())
                scene = scene_from_dict(data, source=f"suite scene '{text}'")
        elif text.endswith((".json", ".JSON")) or Path(text).is_file():
            scene = load_scene_file(Path(text))
        else:
            raise ValueError(
                f"Unknown scene '{text}'. Use one of {', '.join(BUILTIN_SCENES)}, randomized:K "
                "(K >= 0 or inf, e.g. randomized:3), a shift of the suite (suite-dev-<shift> or "
                "suite-final-<shift>; docs/suite.md) or a path to a JSON scene file."
            )
    return scene if physical is None else scene.with_physical(physical)


def _randomized_scene(text: str) -> Scene:
    raw = text.split(":", 1)[1]
    try:
        k = float(raw)
    except ValueError:
        raise ValueError(f"Bad scene '{text}': K must be a number >= 0 or 'inf'") from None
    if not k >= 0:
        raise ValueError(f"Bad scene '{text}': K must be >= 0 or 'inf'")
    name = f"randomized:{_k_to_json(k)}"
    return Scene(name=name, randomize_k=k, description="domain randomization, P(i) ~ i^K distractors")


def _k_to_json(k: float):
    return "inf" if math.isinf(k) else (int(k) if float(k).is_integer() else k)


def _no_duplicate_keys(path: Path):
    """A json object_pairs_hook refusing an object that gives a key twice (json keeps the last without a word)."""
    def hook(pairs: list[tuple[str, object]]) -> dict:
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise ValueError(f"Scene file {path}: the key {key!r} is given twice in one object "
                                 f"({[k for k, _ in pairs]}); JSON would keep the last without a word")
            seen.add(key)
        return dict(pairs)
    return hook


def load_scene_file(path: Path) -> Scene:
    try:
        data = json.loads(Path(path).read_text(), object_pairs_hook=_no_duplicate_keys(path))
    except FileNotFoundError:
        raise FileNotFoundError(f"Scene file not found: {path}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"Scene file {path} is not valid JSON: {exc}") from None
    return scene_from_dict(data, source=str(path))


def scene_from_dict(data: dict, source: str, strict: bool = False) -> Scene:
    """Parse and validate a scene description; errors name the source, the distractor's index and the field.

    Refused: what cannot be simulated (a distractor off the table, on the target cube's sampling square or
    overlapping another one) and malformed values. A rule only the built-in scenes follow (centres in the two
    strips of ALLOWED_REGIONS, hues >= 60 degrees from red, 1 cm between cubes) is a SceneWarning naming the rule,
    so that a deliberate shift (a red distractor, say) stays possible; ``strict`` makes it an error.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{source}: a scene file holds a JSON object")
    unknown = set(data) - _SCENE_KEYS
    if unknown:
        raise ValueError(f"{source}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_SCENE_KEYS)}")
    if "name" not in data:
        raise ValueError(f"{source}: missing key 'name'")
    if not isinstance(data["name"], str) or not data["name"]:
        raise ValueError(f"{source}: 'name' must be a non-empty string, got {data['name']!r}")
    if not isinstance(data.get("description", ""), str):
        raise ValueError(f"{source}: 'description' must be a string, got {data['description']!r}")
    if not isinstance(data.get("physical", False), bool):
        raise ValueError(f"{source}: 'physical' must be true or false, got {data['physical']!r}")
    items = data.get("distractors", [])
    if not isinstance(items, list):
        raise ValueError(f"{source}: 'distractors' must be a list of objects "
                         f"(each with 'pos' and optionally 'size' and 'color'), got {items!r}")
    distractors: list[Distractor] = []
    for i, item in enumerate(items):
        d = _parse_distractor(item, f"{source}: distractors[{i}]")
        _check_placement(d, i, distractors, f"{source}: distractors[{i}]", strict)
        distractors.append(d)
    randomization = _parse_randomize(data["randomize"], f"{source}: 'randomize'") if "randomize" in data else None
    if randomization is not None and distractors:
        raise ValueError(f"{source}: give 'distractors' (a fixed layout) or 'randomize' (drawn each episode), "
                         "not both")
    return Scene(
        name=data["name"],
        distractors=tuple(distractors),
        physical=data.get("physical", False),
        description=data.get("description", ""),
        table=_parse_table(data["table"], f"{source}: 'table'") if "table" in data else None,
        lighting=_parse_lighting(data["lighting"], f"{source}: 'lighting'") if "lighting" in data else None,
        camera=_parse_camera(data["camera"], f"{source}: 'camera'") if "camera" in data else None,
        randomization=randomization,
    )


def _object(value, keys: set[str], where: str, example: str) -> dict:
    if not isinstance(value, dict):
        raise ValueError(f"{where} must be an object such as {example}, got {value!r}")
    unknown = set(value) - keys
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(keys)}")
    return value


def _rgba(value, where: str) -> tuple[float, float, float, float]:
    color = _numbers(value, (3, 4), f"{where} must be [r, g, b] or [r, g, b, a] in [0, 1]")
    if not all(0.0 <= c <= 1.0 for c in color):
        raise ValueError(f"{where} must be [r, g, b] or [r, g, b, a] in [0, 1], got {value}")
    return color + ((1.0,) if len(color) == 3 else ())


def _number(value, where: str, lo: float, hi: float, unit: str = "") -> float:
    (x,) = _numbers([value], (1,), f"{where} must be a number in [{lo:g}, {hi:g}]{unit}")
    if not lo <= x <= hi:
        raise ValueError(f"{where} must be a number in [{lo:g}, {hi:g}]{unit}, got {value!r}")
    return x


def _choice(value, choices: tuple[str, ...], where: str) -> str:
    if value not in choices:
        raise ValueError(f"{where} must be one of {list(choices)}, got {value!r}")
    return value


def _bool(value, where: str) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{where} must be true or false, got {value!r}")
    return value


def _parse_table(value, where: str) -> TableLook:
    t = _object(value, _TABLE_KEYS, where, '{"color": [0.5, 0.4, 0.3], "texture": "checker"}')
    texture = _choice(t.get("texture", "none"), TABLE_TEXTURES, f"{where}.texture")
    return TableLook(rgba=_rgba(t.get("color", list(TABLE_RGBA)), f"{where}.color"), texture=texture)


def _parse_lighting(value, where: str) -> Lighting:
    t = _object(value, _LIGHTING_KEYS, where, '{"intensity": 0.5, "azimuth_deg": 90}')
    return Lighting(intensity=_number(t.get("intensity", 1.0), f"{where}.intensity", *LIGHT_INTENSITY_RANGE),
                    azimuth_deg=_number(t.get("azimuth_deg", 0.0), f"{where}.azimuth_deg", -180.0, 180.0, " degrees"))


def _parse_camera(value, where: str) -> CameraOffset:
    t = _object(value, _CAMERA_KEYS, where, '{"offset": [0.02, 0.0, -0.01]}')
    text = f"{where}.offset must be [dx, dy, dz] in metres, each within +-{MAX_CAMERA_OFFSET:g}"
    offset = _numbers(t.get("offset", [0.0, 0.0, 0.0]), (3,), text)
    if not all(abs(v) <= MAX_CAMERA_OFFSET for v in offset):
        raise ValueError(f"{text}, got {t['offset']}")
    return CameraOffset(pos=offset)


def _parse_randomize(value, where: str) -> Randomization:
    t = _object(value, _RANDOMIZE_KEYS, where, '{"k": 0, "shapes": ["box", "sphere"], "region": "table"}')
    raw_k = t.get("k", "inf")
    k = math.inf if raw_k == "inf" else _number(raw_k, f"{where}.k", 0.0, 1e6, " (or \"inf\")")
    max_count = t.get("max_count", MAX_RANDOM_DISTRACTORS)
    if not isinstance(max_count, int) or isinstance(max_count, bool) or not 1 <= max_count <= 16:
        raise ValueError(f"{where}.max_count must be an integer in [1, 16], got {max_count!r}")
    shapes = t.get("shapes", ["box"])
    if not isinstance(shapes, list) or not shapes:
        raise ValueError(f"{where}.shapes must be a non-empty list of {list(SHAPES)}, got {shapes!r}")
    shapes = tuple(_choice(x, SHAPES, f"{where}.shapes[{i}]") for i, x in enumerate(shapes))
    size = None
    if t.get("size") is not None:
        size = _numbers(t["size"], (2,), f"{where}.size must be [lo, hi] in metres, 0 < lo <= hi <= "
                                          f"{MAX_DISTRACTOR_SIZE}")
        if not 0 < size[0] <= size[1] <= MAX_DISTRACTOR_SIZE:
            raise ValueError(f"{where}.size must be [lo, hi] in metres, 0 < lo <= hi <= {MAX_DISTRACTOR_SIZE}, "
                             f"got {t['size']}")
    return Randomization(
        k=k, max_count=max_count, shapes=shapes, size=size,
        colors=_choice(t.get("colors", "saturated"), RANDOM_COLORS, f"{where}.colors"),
        region=_choice(t.get("region", "strips"), RANDOM_REGIONS, f"{where}.region"),
        table=_bool(t.get("table", False), f"{where}.table"),
        lighting=_bool(t.get("lighting", False), f"{where}.lighting"),
        camera=_number(t.get("camera", 0.0), f"{where}.camera", 0.0, MAX_CAMERA_OFFSET, " metres"),
    )


def _parse_distractor(item, where: str) -> Distractor:
    if not isinstance(item, dict):
        raise ValueError(f"{where}: a distractor is an object such as {{\"pos\": [x, y]}}, got {item!r}")
    unknown = set(item) - _DISTRACTOR_KEYS
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_DISTRACTOR_KEYS)}")
    if "color" in item and "rgba" in item:
        raise ValueError(f"{where}: give 'color' or 'rgba', not both")
    if "pos" not in item:
        raise ValueError(f"{where}: missing key 'pos' ([x, y] in metres)")
    pos = _numbers(item["pos"], (2,), f"{where}: 'pos' must be [x, y] in metres")
    color_key = "rgba" if "rgba" in item else "color"
    rgba = _rgba(item.get(color_key, [0.0, 0.0, 1.0]), f"{where}: '{color_key}'")
    size_text = f"{where}: 'size' (edge length in metres) must be a number in (0, {MAX_DISTRACTOR_SIZE}]"
    (size,) = _numbers([item.get("size", 2 * CUBE_HALF_SIZE)], (1,), size_text)
    if not 0.0 < size <= MAX_DISTRACTOR_SIZE:
        raise ValueError(f"{size_text}, got {size}")
    shape = _choice(item.get("shape", "box"), SHAPES, f"{where}: 'shape'")
    return Distractor(pos=(pos[0], pos[1]), size=size, rgba=rgba, shape=shape)


def _numbers(value, lengths: tuple[int, ...], message: str) -> tuple[float, ...]:
    """A list of finite JSON numbers (not booleans) of one of ``lengths``, as floats; else ValueError(message)."""
    if (not isinstance(value, list) or len(value) not in lengths
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        raise ValueError(f"{message}, got {value!r}")
    return tuple(float(v) for v in value)


def _check_placement(d: Distractor, index: int, placed: list[Distractor], where: str, strict: bool) -> None:
    at = f"at {list(d.pos)} (size {d.size:g})"
    if not on_table(d):
        raise ValueError(f"{where}: {at} it is off the table, whose top spans x {list(TABLE_X_RANGE)}, "
                         f"y {list(TABLE_Y_RANGE)} (the whole cube must rest on it)")
    if overlaps_target_area(d):
        reach = d.half_size + CUBE_HALF_SIZE
        footprint = [[round(lo - CUBE_HALF_SIZE, 6), round(hi + CUBE_HALF_SIZE, 6)] for lo, hi in (CUBE_X_RANGE,
                                                                                                  CUBE_Y_RANGE)]
        refused = [[round(lo - reach, 6), round(hi + reach, 6)] for lo, hi in (CUBE_X_RANGE, CUBE_Y_RANGE)]
        raise ValueError(f"{where}: {at} it overlaps the target cube's sampling square, all the target can "
                         f"cover (its centre is sampled in x {list(CUBE_X_RANGE)}, y {list(CUBE_Y_RANGE)}; its "
                         f"footprint covers x {footprint[0]}, y {footprint[1]}): this distractor's centre must lie "
                         f"outside x ({refused[0][0]:g}, {refused[0][1]:g}) or outside y ({refused[1][0]:g}, "
                         f"{refused[1][1]:g})")
    for j, other in enumerate(placed):
        if boxes_overlap(d, other, gap=0.0):
            raise ValueError(f"{where}: {at} it overlaps distractors[{j}] at {list(other.pos)}")
    broken = []
    if not in_allowed_region(d):
        strips = " or ".join(f"x {list(x)}, y {list(y)}" for x, y in ALLOWED_REGIONS)
        broken.append(f"{at} it lies outside the strips of the built-in scenes ({strips}), where the arms may "
                      "sweep through it")
    _, saturation, _ = colorsys.rgb_to_hsv(*d.rgba[:3])
    if saturation >= 0.2 and hue_distance_from_red(d.rgba) < MIN_HUE_DISTANCE_FROM_RED:
        broken.append(f"its color's hue is {hue_distance_from_red(d.rgba):.0f} degrees from the target's red; the "
                      f"built-in scenes keep >= {MIN_HUE_DISTANCE_FROM_RED:g} degrees")
    for j, other in enumerate(placed):
        if boxes_overlap(d, other):
            broken.append(f"it is less than {MIN_GAP * 100:g} cm from distractors[{j}]; the built-in scenes keep "
                          f"{MIN_GAP * 100:g} cm between cubes")
    for rule in broken:
        if strict:
            raise ValueError(f"{where}: {rule}")
        warnings.warn(f"{where}: {rule} (allowed in a scene file, as a deliberate shift)", SceneWarning,
                      stacklevel=3)


__all__ = [
    "ALLOWED_REGIONS",
    "CameraOffset",
    "Distractor",
    "Lighting",
    "Look",
    "Randomization",
    "TableLook",
    "Scene",
    "SceneIdentity",
    "SceneWarning",
    "boxes_overlap",
    "builtin_scene_of",
    "count_probabilities",
    "hue_distance_from_red",
    "in_allowed_region",
    "load_scene",
    "on_table",
    "overlaps_target_area",
    "safe_path_component",
    "scene_content_key",
    "scene_tag",
]
