"""Typed configuration of every stage, read from a workspace's ``paragon.toml``.

Each stage has one frozen dataclass that validates itself in ``__post_init__``. The workspace
file holds one table per stage (``[generate]`` ...); command-line flags override it, and the
resolved values are stored beside whatever the stage produced.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar


class ConfigError(ValueError):
    """A configuration value is missing, unknown or out of range."""


@dataclass(frozen=True)
class GenerateConfig:
    """How scenes and placement tasks are generated.

    Attributes mirror ``[generate]`` in ``paragon.toml``. Distances are table metres.
    """

    seed: int = 0
    min_objects: int = 4
    max_objects: int = 10
    image_width: int = 640
    image_height: int = 480
    image_format: str = "jpg"  # "jpg" (quality 95) or "png" (lossless, about 10x slower to write)
    renderer: str = "auto"  # "auto" (EGL, falling back to TinyRenderer), "egl" or "tiny"
    ambiguous_fraction: float = 0.3  # share of scenes holding an identical copy of a reference
    comp_fraction: float = 0.5  # share of tasks whose program has 2-3 relations
    comp_star_fraction: float = 0.5  # share of test-split compositional tasks using a held-out signature
    test_fraction: float = 0.2  # share of scenes in the structured test split
    val_fraction: float = 0.1  # share of the other scenes in the structured val split (for choices)
    colour_split: bool = True  # held-out colours appear in test scenes only (never train or val)
    placement_margin: float = 0.015  # every sampled placement satisfies its relations by this much
    placement_candidates: int = 768  # candidate points tried per program
    max_program_tries: int = 30  # programs tried per scene before the scene is skipped
    min_object_pixels: int = 100  # every object shows at least this many pixels at 640x480 (scaled by area)
    min_reference_visibility: float = 0.3  # share of its pixels each reference keeps after the move, at least
    settle_speed: float = 0.01  # m/s and rad/s: below both, a body is at rest
    settle_max_steps: int = 1200  # 5 s at 240 Hz
    camera_jitter_m: float = 0.02
    camera_jitter_deg: float = 2.0
    shard_size: int = 500  # scenes per image folder
    # Scenes simulated one after another in one PyBullet world; each block of them gets a fresh
    # world, so a scene's data depends on the seed, its index and this, never on worker count or
    # on which scenes an interrupted run had already stored.
    scenes_per_world: int = 32

    def __post_init__(self) -> None:
        if not 1 <= self.min_objects <= self.max_objects:
            raise ConfigError(
                f"generate.min_objects={self.min_objects} and max_objects={self.max_objects}: "
                "need 1 <= min_objects <= max_objects"
            )
        if self.min_objects < 3:
            raise ConfigError(
                f"generate.min_objects={self.min_objects}: a task needs a target and at least two references"
            )
        if self.max_objects > 12:
            raise ConfigError(f"generate.max_objects={self.max_objects}: at most 12 objects fit the workspace")
        if self.renderer not in ("auto", "egl", "tiny"):
            raise ConfigError(f"generate.renderer={self.renderer!r}: expected 'auto', 'egl' or 'tiny'")
        if self.min_object_pixels < 0:
            raise ConfigError(f"generate.min_object_pixels={self.min_object_pixels}: expected >= 0")
        for name in (
            "ambiguous_fraction",
            "comp_fraction",
            "comp_star_fraction",
            "test_fraction",
            "val_fraction",
            "min_reference_visibility",
        ):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"generate.{name}={value}: expected a fraction in [0, 1]")
        if self.image_format not in ("jpg", "png"):
            raise ConfigError(f"generate.image_format={self.image_format!r}: expected 'jpg' or 'png'")
        if not (16 <= self.image_width <= 4096 and 16 <= self.image_height <= 4096):
            raise ConfigError(
                f"generate.image_width x image_height = {self.image_width}x{self.image_height}: "
                "expected 16..4096 pixels each"
            )
        if self.placement_margin < 0 or self.placement_candidates < 1 or self.max_program_tries < 1:
            raise ConfigError("generate.placement_margin >= 0, placement_candidates >= 1, max_program_tries >= 1")
        if self.shard_size < 1 or self.settle_max_steps < 1 or self.settle_speed <= 0 or self.scenes_per_world < 1:
            raise ConfigError(
                "generate.shard_size >= 1, settle_max_steps >= 1, settle_speed > 0, scenes_per_world >= 1"
            )


@dataclass(frozen=True)
class StorageConfig:
    """Where the workspace keeps its generated images (``paragon_data.storage``)."""

    # "" keeps them in the workspace's images/ folder; an fsspec URI (s3://bucket/prefix,
    # gs://bucket/prefix, file:///mnt/data/images) stands for that folder instead.
    images: str = ""

    def __post_init__(self) -> None:
        if self.images:
            check_uri(self.images, "storage.images")


def check_uri(uri: str, where: str) -> None:
    """Refuse what is not an fsspec URI of a known filesystem whose path stays where it says."""
    import fsspec

    protocol, sep, path = uri.partition("://")
    if not sep or not path.strip("/"):
        raise ConfigError(
            f"{where} = {uri!r}: expected a URI such as s3://bucket/prefix or file:///mnt/images, "
            'or "" for the workspace\'s images/ folder'
        )
    if protocol not in fsspec.available_protocols():
        raise ConfigError(f"{where} = {uri!r}: fsspec knows no filesystem {protocol!r}")
    if ".." in path.split("/") or any(c in path for c in "?#"):
        raise ConfigError(f"{where} = {uri!r}: the path may hold neither '..' nor '?' or '#'")


@dataclass(frozen=True)
class WorkspaceConfig:
    """Everything in ``paragon.toml``: one section per stage, each a config dataclass.

    A stage adds its section by adding a field here; loading, validation and the default file
    follow from the field's type.
    """

    generate: GenerateConfig = field(default_factory=GenerateConfig)
    hits: HitsConfig = field(default_factory=lambda: HitsConfig())
    crowd: CrowdConfig = field(default_factory=lambda: CrowdConfig())
    verify: VerifyConfig = field(default_factory=lambda: VerifyConfig())
    serve: ServeConfig = field(default_factory=lambda: ServeConfig())
    qc: QCConfig = field(default_factory=lambda: QCConfig())
    split: SplitConfig = field(default_factory=lambda: SplitConfig())
    storage: StorageConfig = field(default_factory=lambda: StorageConfig())


C = TypeVar("C")


def build_section(cls: type[C], values: dict[str, Any], where: str) -> C:
    """Make the dataclass ``cls`` from a TOML table, naming unknown keys and wrong types."""
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(known)}")
    defaults = cls()
    for key, value in values.items():
        expected = type(getattr(defaults, key))
        if expected is float and isinstance(value, int) and not isinstance(value, bool):
            values = {**values, key: float(value)}
        elif not isinstance(value, expected) or (expected is int and isinstance(value, bool)):
            raise ConfigError(f"{where}.{key} = {value!r}: expected {expected.__name__}")
    try:
        return cls(**values)
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from error


def load_config(path: Path) -> WorkspaceConfig:
    """Read and validate ``paragon.toml``; errors name the file and, for syntax, the line and column."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: {err}") from err
    sections = typing.get_type_hints(WorkspaceConfig)
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) [{'], ['.join(unknown)}]; known: {', '.join(sections)}")
    return WorkspaceConfig(
        **{name: build_section(cls, dict(data.get(name, {})), f"{path} [{name}]") for name, cls in sections.items()}
    )


def with_overrides(config: C, **overrides: Any) -> C:
    """A copy of ``config`` with the given non-None values replaced (validated again)."""
    given = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(config, **given) if given else config


def as_dict(config: Any) -> dict[str, Any]:
    """A plain dict of a config dataclass, for JSON and TOML."""
    return dataclasses.asdict(config)


@dataclass(frozen=True)
class HitsConfig:
    """How ``make-hits`` builds crowd batches (``[hits]`` in ``paragon.toml``). Money is US dollars."""

    pairs_per_hit: int = 5  # K: task pairs shown in one HIT
    assignments: int = 3  # A: distinct workers per HIT
    reward_usd: float = 1.40  # paid per assignment (one worker doing one HIT), whole cents
    gold_fraction: float = 0.1  # share of pairs that are gold units (easy, checkable tasks)
    image_base_url: str = ""  # where the batch's images/ will be served; "" = paths relative to the batch
    seconds_per_pair: float = 60.0  # assumed work time per pair, for the pay estimate
    fair_hourly_usd: float = 16.54  # the Crowdsourcing Wage Pledge's minimum; warn below it
    seed: int = 0  # task choice and order
    min_answer_chars: int = 20  # shortest accepted instruction
    max_answer_chars: int = 300  # longest accepted instruction
    frame_height: int = 1200  # HTMLQuestion FrameHeight, pixels
    title: str = "Tell a robot how to tidy a table (one short sentence per pair)"
    description: str = "Look at two pictures of a table and write the request that would make a robot move one object."
    keywords: str = "robot, instruction, writing, table, objects, language"
    assignment_duration_seconds: int = 3600  # time a worker has to finish an accepted HIT
    auto_approval_delay_seconds: int = 259200  # 3 days
    lifetime_seconds: int = 604800  # 7 days on the market

    def __post_init__(self) -> None:
        if not 1 <= self.pairs_per_hit <= 20:
            raise ConfigError(f"hits.pairs_per_hit={self.pairs_per_hit}: expected 1..20 pairs per HIT")
        if not 1 <= self.assignments <= 100:
            raise ConfigError(f"hits.assignments={self.assignments}: expected 1..100 assignments per HIT")
        cents = self.reward_usd * 100
        if not (0.01 <= self.reward_usd <= 100.0) or abs(cents - round(cents)) > 1e-6:
            raise ConfigError(
                f"hits.reward_usd={self.reward_usd}: expected whole cents from 0.01 to 100.00 dollars per assignment"
            )
        if not 0.0 <= self.gold_fraction <= 0.5:
            raise ConfigError(f"hits.gold_fraction={self.gold_fraction}: expected a fraction in [0, 0.5]")
        url = self.image_base_url
        if url and not (url.startswith("https://") or url.startswith("http://")) or any(c.isspace() for c in url):
            raise ConfigError(f"hits.image_base_url={url!r}: expected an http(s):// URL without spaces, or ''")
        if not 1.0 <= self.seconds_per_pair <= 3600.0:
            raise ConfigError(f"hits.seconds_per_pair={self.seconds_per_pair}: expected 1..3600 seconds")
        if self.fair_hourly_usd < 0:
            raise ConfigError(f"hits.fair_hourly_usd={self.fair_hourly_usd}: expected >= 0")
        if not 1 <= self.min_answer_chars <= self.max_answer_chars <= 2000:
            raise ConfigError(
                f"hits.min_answer_chars={self.min_answer_chars}, max_answer_chars={self.max_answer_chars}: "
                "need 1 <= min <= max <= 2000"
            )
        if not 100 <= self.frame_height <= 10000:
            raise ConfigError(f"hits.frame_height={self.frame_height}: expected 100..10000 pixels")
        if not self.title.strip() or not self.description.strip():
            raise ConfigError("hits.title and hits.description must not be empty")
        for name in ("assignment_duration_seconds", "auto_approval_delay_seconds", "lifetime_seconds"):
            if getattr(self, name) < 30:
                raise ConfigError(f"hits.{name}={getattr(self, name)}: expected at least 30 seconds")


@dataclass(frozen=True)
class VerifyConfig:
    """How ``make-hits --kind verify`` builds verify batches (``[verify]`` in ``paragon.toml``):
    people click where the object goes from another person's instruction. The rest of a verify
    batch's settings (gold fraction, image URL, fair rate, limits, HIT times) come from ``[hits]``."""

    units_per_hit: int = 5  # K: instructions (and gold units) shown in one HIT
    verifiers: int = 2  # V: distinct people who follow each instruction (assignments per HIT)
    reward_usd: float = 0.50  # paid per assignment, whole cents
    seconds_per_unit: float = 20.0  # assumed time to read one instruction and click, for the pay estimate
    max_reason_chars: int = 300  # longest optional reason a verifier may give
    title: str = "Show a robot where an object goes (click on a picture, one short request at a time)"
    description: str = "Read a request someone wrote for a robot and click where it asks the object to go."
    keywords: str = "robot, instruction, click, picture, table, objects"

    def __post_init__(self) -> None:
        if not 1 <= self.units_per_hit <= 20:
            raise ConfigError(f"verify.units_per_hit={self.units_per_hit}: expected 1..20 units per HIT")
        if not 1 <= self.verifiers <= 100:
            raise ConfigError(f"verify.verifiers={self.verifiers}: expected 1..100 verifiers per instruction")
        cents = self.reward_usd * 100
        if not (0.01 <= self.reward_usd <= 100.0) or abs(cents - round(cents)) > 1e-6:
            raise ConfigError(
                f"verify.reward_usd={self.reward_usd}: expected whole cents from 0.01 to 100.00 dollars per assignment"
            )
        if not 1.0 <= self.seconds_per_unit <= 3600.0:
            raise ConfigError(f"verify.seconds_per_unit={self.seconds_per_unit}: expected 1..3600 seconds")
        if not 1 <= self.max_reason_chars <= 2000:
            raise ConfigError(f"verify.max_reason_chars={self.max_reason_chars}: expected 1..2000")
        if not self.title.strip() or not self.description.strip():
            raise ConfigError("verify.title and verify.description must not be empty")


@dataclass(frozen=True)
class CrowdConfig:
    """The simulated crowd of ``simulate-workers`` (``[crowd]`` in ``paragon.toml``)."""

    workers: int = 30  # simulated workers in the pool
    bad_fraction: float = 0.2  # share of them that are bad (empty, spam, copy_example, off_topic, too_fast)
    seed: int = 0
    typo_rate: float = 0.005  # mean per-word typo probability of good workers (each persona varies around it)
    vague_rate: float = 0.05  # mean probability that a good worker's answer is vague
    mean_seconds_per_pair: float = 45.0  # mean time a good worker spends on one pair

    def __post_init__(self) -> None:
        if not 1 <= self.workers <= 100000:
            raise ConfigError(f"crowd.workers={self.workers}: expected 1..100000")
        for name in ("bad_fraction", "typo_rate", "vague_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"crowd.{name}={value}: expected a fraction in [0, 1]")
        if not 1.0 <= self.mean_seconds_per_pair <= 3600.0:
            raise ConfigError(f"crowd.mean_seconds_per_pair={self.mean_seconds_per_pair}: expected 1..3600 seconds")


@dataclass(frozen=True)
class ServeConfig:
    """The self-hosted collection server of ``serve`` (``[serve]`` in ``paragon.toml``); flags override it."""

    host: str = "127.0.0.1"  # address to listen on; keep loopback behind a TLS reverse proxy
    port: int = 8000
    annotators: int = 5  # link annotators to have (more are added on a restart, none removed)
    timeout_minutes: float = 30.0  # a HIT handed out and not submitted in this time is offered again
    max_hits_per_annotator: int = 0  # 0 = no limit (set it for a Prolific study that pays a fixed amount)
    recent_answers: int = 50  # answers listed on the admin page
    prolific_new_per_address: int = 3  # new Prolific participant ids one client address may start per hour (0 = any)
    prolific_new_per_minute: int = 30  # new Prolific participant ids per minute, all addresses together (0 = any)

    def __post_init__(self) -> None:
        if not self.host.strip() or any(c.isspace() for c in self.host):
            raise ConfigError(f"serve.host={self.host!r}: expected an address such as 127.0.0.1")
        if not 1 <= self.port <= 65535:
            raise ConfigError(f"serve.port={self.port}: expected 1..65535")
        if not 0 <= self.annotators <= 10000:
            raise ConfigError(f"serve.annotators={self.annotators}: expected 0..10000")
        if not 0 < self.timeout_minutes <= 7 * 24 * 60:
            raise ConfigError(f"serve.timeout_minutes={self.timeout_minutes}: expected more than 0, at most a week")
        if self.max_hits_per_annotator < 0 or self.recent_answers < 0:
            raise ConfigError("serve.max_hits_per_annotator and serve.recent_answers must be >= 0")
        if self.prolific_new_per_address < 0 or self.prolific_new_per_minute < 0:
            raise ConfigError("serve.prolific_new_per_address and serve.prolific_new_per_minute must be >= 0 (0 = any)")


QC_RULES: tuple[str, ...] = (
    "empty",
    "too_short",
    "too_long",
    "not_english",
    "missing_target",
    "off_topic",
    "off_topic_semantic",
    "mentions_unseen",
    "duplicate",
    "near_duplicate",
    "copy_of_example",
    "too_fast",
    "failed_gold",
    "gold_unread",
)


@dataclass(frozen=True)
class QCConfig:
    """Quality control of collected instructions (``[qc]`` in ``paragon.toml``; docs/qc.md).

    Each rule in ``reject_rules`` rejects the answer it fails, each in ``review_rules`` sends it to
    review; a rule in neither list is off. The thresholds below belong to the rules they name.
    """

    reject_rules: list[str] = field(
        default_factory=lambda: [
            "empty",
            "too_short",
            "not_english",
            "off_topic",
            "off_topic_semantic",
            "duplicate",
            "copy_of_example",
        ]
    )
    review_rules: list[str] = field(
        default_factory=lambda: [
            "too_long",
            "missing_target",
            "mentions_unseen",
            "near_duplicate",
            "too_fast",
            "failed_gold",
            "gold_unread",
        ]  # fmt: skip
    )
    min_words: int = 4  # too_short: fewer words than this
    max_words: int = 60  # too_long: more words than this
    min_ascii_letter_share: float = 0.9  # not_english: share of letters that are a-z
    min_common_word_share: float = 0.25  # not_english: share of words from the English word list
    unseen_words: list[str] = field(  # mentions_unseen: words (one each) for what the robot cannot see
        default_factory=lambda: [
            "image",
            "images",
            "picture",
            "pictures",
            "photo",
            "photos",
            "pic",
            "pics",
            "screenshot",
            "screen",
            "frame",
            "originally",
        ]  # fmt: skip
    )
    duplicate_min_words: int = 3  # duplicate: shorter answers are left to too_short
    duplicate_same_task_min_words: int = 10  # duplicate / near_duplicate by another worker: only this long
    duplicate_min_unusual_words: int = 3  # ... and with this many words outside the common English words
    near_duplicate_jaccard: float = 0.8  # near_duplicate: word-set Jaccard with another worker's answer
    copy_example_jaccard: float = 0.8  # copy_of_example: word-set Jaccard with the HIT's example
    min_seconds_per_pair: float = 4.0  # too_fast: seconds_k (or WorkTimeInSeconds / pairs) under this
    assignment_reject_share: float = 0.5  # an assignment is rejected when this share of its answers is
    worker_min_answers: int = 5  # worker statistics flag a worker only after this many answers
    worker_max_failure_rate: float = 0.5  # flag: reject-level share above this, with worker_confidence
    worker_min_gold: int = 1  # gold units (passed or missed) a worker must have before accuracy counts
    worker_min_gold_agreement: float = 0.5  # flag: gold accuracy below this, with worker_confidence
    worker_confidence: float = 0.95  # flag only when the posterior probability of the above exceeds this
    worker_min_median_seconds: float = 6.0  # flag: median seconds per pair below this
    worker_min_followed: float = 0.5  # flag: share of verifications following the writer's instructions below this
    verify_min_verifications: int = 2  # verifiers an instruction needs before verification approves or reviews it
    semantic: bool = False  # off_topic_semantic runs (sentence embeddings: tens of minutes per 100K new answers on CPU)
    semantic_margin: float = 0.1  # off_topic_semantic: another pair's similarity exceeds its own by this

    def __post_init__(self) -> None:
        for name in ("reject_rules", "review_rules", "unseen_words"):
            if not all(isinstance(v, str) for v in getattr(self, name)):
                raise ConfigError(f"qc.{name}: expected a list of strings")
        unknown = sorted(set(self.reject_rules + self.review_rules) - set(QC_RULES))
        if unknown:
            raise ConfigError(f"qc: unknown rule(s) {', '.join(unknown)}; rules: {', '.join(QC_RULES)}")
        both = sorted(set(self.reject_rules) & set(self.review_rules))
        if both:
            raise ConfigError(f"qc: rule(s) {', '.join(both)} in both reject_rules and review_rules")
        if not 1 <= self.min_words <= self.max_words:
            raise ConfigError(f"qc.min_words={self.min_words}, max_words={self.max_words}: need 1 <= min <= max")
        for name in (
            "min_ascii_letter_share",
            "min_common_word_share",
            "near_duplicate_jaccard",
            "copy_example_jaccard",
            "assignment_reject_share",
            "worker_max_failure_rate",
            "worker_min_gold_agreement",
            "worker_confidence",
            "worker_min_followed",
            "semantic_margin",
        ):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"qc.{name}={value}: expected a fraction in [0, 1]")
        for name in (
            "duplicate_min_words", "duplicate_same_task_min_words", "worker_min_answers", "worker_min_gold",
            "verify_min_verifications",
        ):  # fmt: skip
            if getattr(self, name) < 1:
                raise ConfigError(f"qc.{name}={getattr(self, name)}: expected at least 1")
        if self.duplicate_min_unusual_words < 0:
            raise ConfigError(f"qc.duplicate_min_unusual_words={self.duplicate_min_unusual_words}: expected >= 0")
        if self.min_seconds_per_pair < 0 or self.worker_min_median_seconds < 0:
            raise ConfigError("qc.min_seconds_per_pair and qc.worker_min_median_seconds must be >= 0")

    @property
    def active_rules(self) -> dict[str, str]:
        """Rule name -> action (``reject`` / ``review``) of every rule that is on."""
        return {**{r: "review" for r in self.review_rules}, **{r: "reject" for r in self.reject_rules}}


@dataclass(frozen=True)
class SplitConfig:
    """The human train/val/test split (``[split]`` in ``paragon.toml``): frozen once made."""

    test_size: int = 2000  # approved instructions wanted in test (the paper: 2K)
    val_fraction: float = 0.1  # share of the remaining scenes' instructions in val
    max_test_fraction: float = 0.3  # while data is scarce, test takes at most this share of it
    seed: int = 0
    include_simulated: bool = False  # count simulated answers (the simulated crowd) as well

    def __post_init__(self) -> None:
        if self.test_size < 0:
            raise ConfigError(f"split.test_size={self.test_size}: expected >= 0")
        for name in ("val_fraction", "max_test_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ConfigError(f"split.{name}={value}: expected a fraction in [0, 1)")
