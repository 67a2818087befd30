"""Training of CCTNet (and of its ablations / the OverlapTransformer-style baseline) on KITTI-layout data.

One step: 6 query and 6 reference range images from one sequence, the 6 x 6 ground-truth overlap matrix
(Eq. 10, from the cached tables), the overlap regression loss of Eq. (9) (or the lazy-triplet baseline
loss), Adam at 1e-3. Each query's own reference is drawn from its high-overlap, mid-overlap or zero-overlap
partners in a configured mix, with a share of the positives taken from revisits (frames far apart in time
but close in space) so that the net must recognise places, not consecutive scans.

Everything slow happens once, before the loop: range images are projected and cached per sequence
(model/scan_cache.py) and the overlap tables computed and cached (model/overlap.py).

A run directory ``runs/<name>/`` holds: ``config.json`` (the resolved config), ``log.csv``, ``loss.png``,
``last.pt`` (training state: weights, optimiser, step, RNG, the weight average when ``ema_decay`` is on;
resumable with the same ``ema_decay``), ``best.pt`` (the model selected by
validation Recall@1, in the shipped checkpoint format) and ``val.json``.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import platform
import random
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from model.augment import RANDOM_SENSORS, AugmentConfig, Augmenter
from model.overlap import DEFAULT_DELTA, cached_overlap_table, window_pairs
from model.range_image import LidarSpec, get_preset
from model.scan_cache import CachedSequence, cache_sequence, find_sequences, wait_until_complete

if TYPE_CHECKING:  # torch is imported lazily at run time
    import torch

    from model.net_config import CCTNetConfig

LOSSES = ("overlap", "overlap_cosine", "overlap_listwise", "triplet", "triplet_all")
TRIPLET_LOSSES = ("triplet", "triplet_all")
PAIRS = ("query_reference", "all")
LR_SCHEDULES = ("constant", "cosine")
HIGH_OVERLAP: float = 0.5
MID_OVERLAP: float = 0.1
POSITIVE_OVERLAP: float = 0.3  # evaluation's true-match threshold: lower-overlap frames are negatives
VAL_CRITERIA = ("overlap", "distance")
BANK_BATCH: int = 16  # scans per forward pass when (re)encoding the hard-negative bank
STATE_FORMAT = "cctnet-train-state"
VAL_WAIT_S: float = 1800.0


@dataclass
class TrainConfig:
    """A training run; every field can be set in the JSON config file (``model`` takes CCTNetConfig keys).

    Args:
        name: run name; the run directory is ``runs_dir/name``.
        train: dataset roots (each ``.../sequences/NN`` or a directory holding ``sequences/``).
        val: validation dataset roots (model selection; Recall@1 pooled over their queries); empty = none.
        lidar: LidarSpec preset name of the range images, or a dict of LidarSpec fields.
        split_lidar: the geometry (preset name or LidarSpec fields) of a train or val root whose scans are
            not ``lidar``'s, keyed by the root as it appears in ``train`` / ``val``. It must make ``lidar``'s
            image size: such a split's scans are projected with their own rows (a map of that geometry is
            fed to the model the same way, ``service.maps.image_spec``). Sensor randomisation, which
            re-samples ``lidar``'s images through other beam tables, is not applied to them.
        model: CCTNetConfig overrides (arch, circular, rtm, ccm_channels, d_model, ...).
        loss: "overlap" (Eq. 9), "overlap_cosine" (Eq. 9 on max(cos, 0)), "overlap_listwise" (overlap_cosine
            plus ``listwise_weight`` x the listwise ranking term of ``model.losses.overlap_listwise_loss``,
            beyond the paper), "triplet" (lazy triplet, OverlapTransformer's baseline loss) or
            "triplet_all" (the mean over every active triplet of the batch; see
            ``model.losses.batch_all_triplet_loss``). Triplet losses use only the query-reference pairs.
        listwise_weight, listwise_temperature: the listwise term's weight and softmax temperature.
        steps, batch, lr: optimisation (batch = queries = references per step, 6 in the paper).
        mix: shares of high (>= 0.5), mid (0.1-0.5) and zero-overlap references for the batch's queries.
        revisit_share: share of high/mid references taken from revisits when the query has any.
        revisit_gap: frames a partner must be apart to count as a revisit.
        pair_max_distance: overlap tables cover pairs closer than this (m); farther pairs count as 0.
        frame_stride: use every k-th frame of the training sequences (tables shrink by k^2).
        augment_roll: roll each image by a random number of columns (a random yaw; labels unchanged).
        row_dropout, translate_m, occlusion_share, occlusion_max_deg, range_noise_m, sensor_share, sensors:
            the augmentations of ``model.augment`` (``AugmentConfig``), applied after the roll to every
            query and reference image; all 0 = off (nothing drawn, the images as they were).
        target_radius_m: 0 = the training target is Over() of Eq. (10), as in the paper; > 0 multiplies it
            by ``max(0, 1 - d / target_radius_m)``, d the two frames' planar distance (beyond the paper).
            Over() stays above 0.3 for frames of one street 20-40 m apart (docs/evaluation.md), so the plain
            target never asks the descriptor to tell a frame 4 m away from one 20 m away; the sharpened one
            does, and the partner bands, hard negatives and loss all follow it.
        listwise_radius_m: (loss "overlap_listwise") 0 = the listwise term ranks by the regression's target;
            > 0 = it ranks by ``target x max(0, 1 - d / listwise_radius_m)`` and the partner bands and hard
            negatives are drawn by that sharpened target, while Eq. (9) keeps regressing the plain one. The
            regression then keeps the overlap structure the descriptor has learned, and the ranking term asks
            it to put the frame a few metres away above the look-alike 20 m down the same street, with those
            look-alikes in the batch as hard negatives (beyond the paper).
        translate_labels: (with listwise_radius_m) the ranking target's distance d of a translated image
            is measured from where the translation put it (its pose moved by the shift, turned by its yaw
            roll), not from its frame's pose; Over() and the regression target stay as they are. The
            ranking target's scale (one frame step along a street, about 3 m) is that of the shift
            (``translate_m``), so unchanged labels would teach the descriptor to ignore the very offsets
            the ranking asks it to tell apart (beyond the paper).
        val_every, val_max_frames, val_exclusion: validation cadence, subsample and exclusion window.
        val_criterion, val_distance_m: what counts as a true match in validation: "overlap" (Over() > 0.3)
            or "distance" (a database frame within ``val_distance_m``), as ``cctnet eval --criterion``.
        checkpoint_every: steps between ``last.pt`` saves.
        snapshot_steps: at these steps, copy the best-so-far model to ``best_step<N>.pt`` (so a longer run
            also yields the model it would have selected with a shorter budget, for equal-budget tables).
        max_minutes: stop (and save) after this wall time, 0 = no limit; the run resumes later.
        threads: torch CPU threads (0 = leave torch's default).
        device: "auto" (CUDA when present, else CPU), "cpu" or "cuda".
        group_size: queries per sampled place (1 = independent queries; 2 = each place also gives a
            high-overlap second query, so the 6 x 6 matrix holds more positive pairs).
        pairs: (overlap losses) "query_reference" supervises the B x B query-reference pairs of a batch
            (the paper's Eq. 9); "all" supervises every pair of its 2B images (query-query and
            reference-reference too: three times the labels from the same forward pass; each pair is a
            (query, reference) pair of Eq. 9).
        lr_schedule: "constant" (lr throughout) or "cosine" (from lr at step 0 down to lr_min at ``steps``,
            computed from the step alone, so a resumed run continues the same curve).
        lr_min: the cosine schedule's final learning rate.
        hard_share: probability that a reference is a hard negative: one of the ``hard_pool`` frames whose
            descriptors are currently most similar to the query's while their overlap is below
            ``POSITIVE_OVERLAP`` (the frames that would be false top-1 matches in evaluation). Eq. (9) is
            unchanged; only the sampling of its low-overlap pairs is. 0 = random low-overlap pairs only.
        hard_pool: how many of the most similar low-overlap frames a hard negative is drawn from.
        hard_refresh_every: steps between re-encoding every training frame into the descriptor bank that
            hard negatives are mined from (the batch's own descriptors update it after every step too).
        init_from: a checkpoint (shipped format) whose weights start a fresh run (fine-tuning, lr drops);
            its ``model`` config must match, except that a run may add ``relative_position_bias`` to a model
            without it (the bias starts at zero, so the run starts from the same descriptors).
        position_bias_lr_factor: the learning rate of the position-bias table
            (``model.relative_position_bias``) as a multiple of ``lr``. Adam moves a parameter by about the
            learning rate a step, so at a fine-tune's 1e-4 a zero table would reach 0.06 in 600 steps, where
            a bias changes the attention only from about 1 (the shipped model's attention over columns is
            near-uniform: largest weight 0.0023 of 900 columns).
        ema_decay: 0 = off; otherwise keep an exponential moving average of the weights (beyond the paper),
            ``ema = d * ema + (1 - d) * weights`` after every step, and validate and save ``best.pt`` from
            it. Fine-tunes swing by several points of val Recall@1 between checkpoints; the average is the
            usual remedy. It starts from the run's initial weights and is resumed with ``last.pt``.
    """

    name: str = "cctnet"
    train: list[str] = field(default_factory=lambda: ["datasets/train"])
    val: list[str] = field(default_factory=lambda: ["datasets/val"])
    lidar: str | dict[str, Any] = "HDL-64E"
    split_lidar: dict[str, Any] = field(default_factory=dict)
    model: dict[str, Any] = field(default_factory=dict)
    loss: str = "overlap"
    loss_reduction: str = "mean"
    listwise_weight: float = 1.0
    listwise_temperature: float = 0.1
    steps: int = 1000
    batch: int = 6
    lr: float = 1e-3
    seed: int = 0
    mix: tuple[float, float, float] = (0.5, 0.25, 0.25)
    revisit_share: float = 0.5
    revisit_gap: int = 100
    pair_max_distance: float = 40.0
    frame_stride: int = 1
    augment_roll: bool = True
    row_dropout: float = 0.0
    translate_m: float = 0.0
    occlusion_share: float = 0.0
    occlusion_max_deg: float = 45.0
    range_noise_m: float = 0.0
    sensor_share: float = 0.0
    sensors: list[str] = field(default_factory=lambda: list(RANDOM_SENSORS))
    val_every: int = 200
    val_max_frames: int = 0
    val_exclusion: int = 100
    val_criterion: str = "overlap"
    val_distance_m: float = 4.0
    target_radius_m: float = 0.0
    listwise_radius_m: float = 0.0
    translate_labels: bool = False
    checkpoint_every: int = 100
    snapshot_steps: list[int] = field(default_factory=list)
    max_minutes: float = 0.0
    threads: int = 0
    device: str = "auto"
    init_from: str = ""
    ema_decay: float = 0.0
    position_bias_lr_factor: float = 100.0
    group_size: int = 1
    pairs: str = "query_reference"
    lr_schedule: str = "constant"
    lr_min: float = 1e-5
    hard_share: float = 0.0
    hard_pool: int = 10
    hard_refresh_every: int = 250
    delta: float = DEFAULT_DELTA
    runs_dir: str = "runs"
    cache_dir: str = "runs/cache"
    progress: bool = True

    def __post_init__(self) -> None:
        self.mix = tuple(float(m) for m in self.mix)  # type: ignore[assignment]
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if len(self.mix) != 3 or min(self.mix) < 0 or sum(self.mix) <= 0:
            raise ValueError(f"mix needs three non-negative shares, got {self.mix}")
        if self.position_bias_lr_factor <= 0:
            raise ValueError(f"position_bias_lr_factor must be positive, got {self.position_bias_lr_factor}")
        if self.steps < 1 or self.batch < 2 or self.lr <= 0 or self.frame_stride < 1 or self.group_size < 1:
            raise ValueError("need steps >= 1, batch >= 2, lr > 0, frame_stride >= 1, group_size >= 1")
        if not 0.0 <= self.hard_share <= 1.0 or self.hard_pool < 1 or self.hard_refresh_every < 1:
            raise ValueError("need 0 <= hard_share <= 1, hard_pool >= 1 and hard_refresh_every >= 1")
        if self.lr_schedule not in LR_SCHEDULES or (self.lr_schedule == "cosine"
                                                     and not 0 <= self.lr_min <= self.lr):
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES} and 0 <= lr_min <= lr")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.val_criterion not in VAL_CRITERIA or self.val_distance_m <= 0 or self.target_radius_m < 0:
            raise ValueError(f"val_criterion must be one of {VAL_CRITERIA}, val_distance_m > 0 and "
                             f"target_radius_m >= 0")
        if self.listwise_radius_m < 0 or (self.listwise_radius_m > 0 and self.loss != "overlap_listwise"):
            raise ValueError("listwise_radius_m must be >= 0, and > 0 only with loss overlap_listwise")
        if self.translate_labels and self.listwise_radius_m <= 0:
            raise ValueError("translate_labels needs listwise_radius_m > 0 (it moves the ranking target)")
        if self.pairs not in PAIRS:
            raise ValueError(f"pairs must be one of {PAIRS}, got {self.pairs!r}")
        if isinstance(self.train, str):
            self.train = [self.train]
        if isinstance(self.val, str):
            self.val = [self.val] if self.val else []
        unknown = sorted(set(self.split_lidar) - set(self.train) - set(self.val))
        if unknown:
            raise ValueError(f"split_lidar names roots that are neither train nor val: {unknown}")
        shape = resolve_spec(self.lidar).shape
        for root in self.split_lidar:
            if self.spec_for(root).shape != shape:
                raise ValueError(f"split_lidar[{root!r}] makes {self.spec_for(root).shape} images, not "
                                 f"lidar's {shape}")
        self.sensors = list(self.sensors)
        self.augment_config()  # refuses bad strengths and unknown sensors before any data is read

    def spec_for(self, root: str) -> LidarSpec:
        """The geometry of the range images of a train or val root."""
        return resolve_spec(self.split_lidar.get(root, self.lidar))

    def augment_config(self) -> AugmentConfig:
        return AugmentConfig(row_dropout=self.row_dropout, translate_m=self.translate_m,
                             occlusion_share=self.occlusion_share, occlusion_max_deg=self.occlusion_max_deg,
                             range_noise_m=self.range_noise_m, sensor_share=self.sensor_share,
                             sensors=tuple(self.sensors))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        from model.net_config import known_fields

        return cls(**known_fields(cls, data, "training config keys"))

    @classmethod
    def from_file(cls, path: str | Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
        """The config file's run, with ``overrides`` applied: a key ``a.b`` sets field ``b`` of the dict
        field ``a`` (``model.rtm``), any other key replaces that field."""
        data = json.loads(Path(path).read_text())
        for key, value in (overrides or {}).items():
            head, _, field_name = key.partition(".")
            if field_name:
                nested = data.get(head) or {}
                if not isinstance(nested, dict):
                    raise ValueError(f"{key}: {head} is not a dict field")
                data[head] = {**nested, field_name: value}
            else:
                data[key] = value
        return cls.from_dict(data)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["mix"] = list(self.mix)
        return data

    @property
    def run_dir(self) -> Path:
        return Path(self.runs_dir) / self.name


@dataclass
class TrainingSequence:
    """A cached sequence with its (symmetric, dense) training target, partner lists for sampling and the
    ranking target the partners and hard negatives are drawn by (None = the training target itself)."""

    seq: CachedSequence
    frames: np.ndarray
    overlap: np.ndarray
    high: list[np.ndarray]
    mid: list[np.ndarray]
    revisit_high: list[np.ndarray]
    revisit_mid: list[np.ndarray]
    bank: np.ndarray | None = None  # [len(frames), D] descriptors for hard-negative mining, None = not yet
    rank: np.ndarray | None = None

    @property
    def ranking(self) -> np.ndarray:
        """The matrix partners, hard negatives and the listwise term follow."""
        return self.overlap if self.rank is None else self.rank


def prepare_sequence(seq: CachedSequence, config: TrainConfig, progress: bool) -> TrainingSequence:
    """Overlap table (cached) over the strided frames, and partner lists by overlap band."""
    frames = np.arange(0, len(seq), config.frame_stride)
    poses = seq.poses[frames]
    pairs = window_pairs(poses, seq.spec, config.delta, exclusion=0, max_distance=config.pair_max_distance)
    sub_ranges = seq.ranges if config.frame_stride == 1 else seq.ranges[frames]
    table = cached_overlap_table(sub_ranges, poses, pairs, seq.spec, Path(config.cache_dir), config.delta,
                                 progress=progress)
    # Over() is nearly symmetric (the denominator is; the reprojection differs by pixel rounding), so the
    # later-frame-as-query value stands for both orders and halves the table.
    dense = table.dense(symmetric=True)
    if config.target_radius_m > 0:
        dense = dense * distance_weight(poses, config.target_radius_m)
    rank = dense * distance_weight(poses, config.listwise_radius_m) if config.listwise_radius_m > 0 else None
    ranking = dense if rank is None else rank
    idx = np.arange(len(frames))
    high, mid, rhigh, rmid = [], [], [], []
    for i in idx:
        row = ranking[i]
        far = np.abs(idx - i) * config.frame_stride > config.revisit_gap
        h = (row >= HIGH_OVERLAP) & (idx != i)
        m = (row >= MID_OVERLAP) & (row < HIGH_OVERLAP)
        high.append(np.nonzero(h)[0])
        mid.append(np.nonzero(m)[0])
        rhigh.append(np.nonzero(h & far)[0])
        rmid.append(np.nonzero(m & far)[0])
    return TrainingSequence(seq, frames, dense, high, mid, rhigh, rmid, rank=rank)


def distance_weight(poses: np.ndarray, radius_m: float) -> np.ndarray:
    """``max(0, 1 - d / radius_m)`` for every pair of frames, d their planar (x, y) distance: [N, N]."""
    return planar_weight(poses[:, :2, 3], radius_m)


def planar_weight(xy: np.ndarray, radius_m: float) -> np.ndarray:
    """``max(0, 1 - d / radius_m)`` for every pair of (N, 2) positions, d their distance: [N, N]."""
    d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
    return np.clip(1.0 - d / radius_m, 0.0, 1.0).astype(np.float32)


def viewpoint_xy(poses: np.ndarray, rolls: np.ndarray, viewpoints: np.ndarray, width: int) -> np.ndarray:
    """World (x, y) from which each augmented image is seen: [N, 2].

    ``poses`` [N, 4, 4] are the frames' sensor poses, ``rolls`` the columns each image was rolled by and
    ``viewpoints`` [N, 2] the translation's viewpoint in the rolled image's frame (``Augmenter.apply``).
    Rolling by s columns lowers every azimuth by ``2 pi s / width`` (``pixel_coordinates``: the column
    grows as the azimuth falls), so the rolled frame is the sensor's turned by that angle and a viewpoint
    in it is turned back by it before the pose takes it to the world."""
    theta = 2.0 * np.pi * np.asarray(rolls, dtype=np.float64) / width
    c, s = np.cos(theta), np.sin(theta)
    vx, vy = viewpoints[:, 0], viewpoints[:, 1]
    local = np.stack([c * vx - s * vy, s * vx + c * vy, np.zeros_like(vx)], axis=1)
    return poses[:, :2, 3] + np.einsum("nij,nj->ni", poses[:, :2, :3], local)


class BatchSampler:
    """Draws (queries, references, 6x6 overlap) batches from the training sequences."""

    def __init__(self, sequences: list[TrainingSequence], config: TrainConfig,
                 rng: np.random.Generator) -> None:
        self.sequences = sequences
        self.config = config
        self.rng = rng
        # The model's geometry gets every augmentation; splits of another geometry (split_lidar) the same
        # ones but no sensor randomisation, which re-samples the model geometry's rows.
        spec, augment = resolve_spec(config.lidar), config.augment_config()
        own = replace(augment, sensor_share=0.0)
        self.augmenters = {s.seq.spec: Augmenter(own, s.seq.spec) for s in sequences if s.seq.spec != spec}
        self.augmenters[spec] = Augmenter(augment, spec)
        sizes = np.array([len(s.frames) for s in sequences], dtype=np.float64)
        self.weights = sizes / sizes.sum()
        mix = np.asarray(config.mix, dtype=np.float64)
        self.mix = mix / mix.sum()
        # The last batch (its sequence, frame indices and viewpoints), for update_bank and last_ranking.
        self.last: tuple[TrainingSequence, np.ndarray, np.ndarray] | None = None

    def _hard_negative(self, ts: TrainingSequence, q: int) -> int | None:
        """A low-overlap frame among the ``hard_pool`` most similar to ``q`` by the bank, or None."""
        if ts.bank is None:
            return None
        sims = ts.bank @ ts.bank[q]
        low = np.nonzero(ts.ranking[q] < POSITIVE_OVERLAP)[0]
        if not len(low):
            return None
        pool = low[np.argsort(-sims[low])[: self.config.hard_pool]]
        return int(self.rng.choice(pool))

    def _partner(self, ts: TrainingSequence, q: int) -> int:
        if self.config.hard_share > 0 and self.rng.random() < self.config.hard_share:
            hard = self._hard_negative(ts, q)
            if hard is not None:
                return hard
        band = self.rng.choice(3, p=self.mix)
        n = len(ts.frames)
        if band < 2:
            pool = ts.high[q] if band == 0 else ts.mid[q]
            revisit = ts.revisit_high[q] if band == 0 else ts.revisit_mid[q]
            if len(revisit) and self.rng.random() < self.config.revisit_share:
                pool = revisit
            if len(pool):
                return int(self.rng.choice(pool))
        for _ in range(32):  # zero-overlap partner (or fallback when the band is empty)
            r = int(self.rng.integers(n))
            if ts.ranking[q, r] == 0.0:
                return r
        return int(self.rng.integers(n))

    def sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(queries [B,h,w] float32, references [B,h,w] float32, query x reference overlap [B,B] float32,
        overlap among all 2B images [2B,2B] float32 with 1 on the diagonal)."""
        ts = self.sequences[int(self.rng.choice(len(self.sequences), p=self.weights))]
        n = len(ts.frames)
        group = self.config.group_size
        places = -(-self.config.batch // group)
        anchors = self.rng.choice(n, size=places, replace=n < places)
        queries_list: list[int] = []
        for a in anchors:
            queries_list.append(int(a))
            for _ in range(group - 1):  # more queries at the same place: more positive pairs per batch
                pool = ts.revisit_high[a] if len(ts.revisit_high[a]) else ts.high[a]
                queries_list.append(int(self.rng.choice(pool)) if len(pool) else int(self.rng.integers(n)))
        queries = np.array(queries_list[: self.config.batch])
        refs = np.array([self._partner(ts, int(q)) for q in queries])
        overlap = ts.overlap[np.ix_(queries, refs)].astype(np.float32)
        both = np.concatenate([queries, refs])
        full = ts.overlap[np.ix_(both, both)].astype(np.float32)
        np.fill_diagonal(full, 1.0)  # a scan overlaps itself wholly (Sim of a descriptor with itself is 1)
        q_img = np.asarray(ts.seq.ranges[ts.frames[queries]], dtype=np.float32)
        r_img = np.asarray(ts.seq.ranges[ts.frames[refs]], dtype=np.float32)
        rolls = np.zeros(len(both), dtype=np.int64)
        if self.config.augment_roll:
            (q_img, q_roll), (r_img, r_roll) = self._roll(q_img), self._roll(r_img)
            rolls = np.concatenate([q_roll, r_roll])
        augment = self.augmenters[ts.seq.spec]  # inactive: images untouched, viewpoints (0, 0), no draws
        (q_img, q_view), (r_img, r_view) = augment.apply(q_img, self.rng), augment.apply(r_img, self.rng)
        viewpoints = np.concatenate([q_view, r_view])
        seen_from = viewpoint_xy(ts.seq.poses[ts.frames[both]], rolls, viewpoints, ts.seq.spec.width)
        self.last = (ts, both, seen_from)
        return q_img, r_img, overlap, full

    def last_ranking(self) -> np.ndarray:
        """The ranking target among the last batch's 2B images [2B, 2B] (1 on the diagonal), ordered as
        ``sample``'s full overlap; it is that matrix itself unless ``listwise_radius_m`` is set."""
        if self.last is None:
            raise RuntimeError("last_ranking needs a sampled batch")
        ts, both, xy = self.last
        if self.config.translate_labels:
            full = ts.overlap[np.ix_(both, both)] * planar_weight(xy, self.config.listwise_radius_m)
        else:
            full = ts.ranking[np.ix_(both, both)]
        full = full.astype(np.float32)
        np.fill_diagonal(full, 1.0)
        return full

    def update_bank(self, descriptors: np.ndarray) -> None:
        """Write the last batch's descriptors (queries then references) into its sequence's bank."""
        if self.last is None:
            raise RuntimeError("update_bank needs a sampled batch")
        ts, frames, _ = self.last
        if ts.bank is not None:
            ts.bank[frames] = descriptors

    def _roll(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Images rolled by random column counts, and those counts."""
        shifts = self.rng.integers(0, images.shape[2], len(images))
        return np.stack([np.roll(x, int(s), axis=1) for x, s in zip(images, shifts, strict=True)]), shifts


class NetEncoder:
    """The ``LoadedModel.encode`` interface around a network being trained (eval mode while encoding)."""

    def __init__(self, net: Any, spec: LidarSpec, device: Any, name: str) -> None:
        self.net = net
        self.config = net.config
        self.spec = spec
        self.device = device
        self.name = name

    def encode(self, range_images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch

        from model.cctnet import prepare_input

        was_training = self.net.training
        self.net.eval()
        with torch.inference_mode():
            x = prepare_input(range_images, self.config.range_scale).to(self.device)
            features = self.net.forward_features(x)
            desc = self.net.forward_head(features)
        self.net.train(was_training)
        return desc.float().cpu().numpy(), features.float().cpu().numpy()


def update_ema(ema: torch.nn.Module, net: torch.nn.Module, decay: float) -> None:
    """``ema <- decay * ema + (1 - decay) * net`` for every floating tensor of the module state (weights and
    BatchNorm running statistics); integer buffers (BatchNorm's batch counters) are copied."""
    import torch

    with torch.no_grad():
        for mine, theirs in zip(ema.state_dict().values(), net.state_dict().values(), strict=True):
            if mine.is_floating_point():
                mine.mul_(decay).add_(theirs, alpha=1.0 - decay)
            else:
                mine.copy_(theirs)


def learning_rate(config: TrainConfig, step: int) -> float:
    """The learning rate of step ``step`` (0-based) under the configured schedule."""
    if config.lr_schedule == "constant":
        return config.lr
    progress = min(step / config.steps, 1.0)
    return config.lr_min + 0.5 * (config.lr - config.lr_min) * (1.0 + math.cos(math.pi * progress))


LR_FACTOR = "lr_factor"  # each optimiser group's multiple of the scheduled learning rate
POSITION_BIAS_KEY = "rtm.position_bias.table"


def parameter_groups(net: torch.nn.Module, config: TrainConfig) -> list[dict[str, Any]]:
    """The optimiser's groups: the position-bias table (if any) at ``position_bias_lr_factor``, the rest
    at 1."""
    named = dict(net.named_parameters())
    bias = [named.pop(POSITION_BIAS_KEY)] if POSITION_BIAS_KEY in named else []
    groups = [{"params": list(named.values()), LR_FACTOR: 1.0}]
    if bias:
        groups.append({"params": bias, LR_FACTOR: config.position_bias_lr_factor})
    return groups


# Model config fields that add or change no weights: a fine-tune may set them differently from its start.
WEIGHTLESS_FIELDS: tuple[str, ...] = ("azimuth_spectrum_bins", "azimuth_spectrum_weight")


def load_start_weights(net: torch.nn.Module, run_config: CCTNetConfig, start: Any, source: str) -> None:
    """``init_from``'s weights into the run's network; a run may add the position bias (zero) to a model
    that had none and change the azimuth spectrum (it has no weights), any other difference of the model
    configs is a ValueError."""
    start_config = replace(start.config, **{name: getattr(run_config, name) for name in WEIGHTLESS_FIELDS})
    with_bias = replace(start_config, relative_position_bias=True)
    if start_config == run_config:
        net.load_state_dict(start.net.state_dict())
    elif with_bias == run_config:
        missing, unexpected = net.load_state_dict(start.net.state_dict(), strict=False)
        if missing != [POSITION_BIAS_KEY] or unexpected:
            raise ValueError(f"init_from {source}: weights do not match (missing {missing}, "
                             f"extra {unexpected})")
    else:
        raise ValueError(f"init_from {source}: model config differs from the run's")


def refresh_banks(encoder: NetEncoder, sequences: list[TrainingSequence], batch: int) -> None:
    """Encode every training frame with the current network (eval mode) into its sequence's bank."""
    for ts in sequences:
        parts = [encoder.encode(np.asarray(ts.seq.ranges[ts.frames[i:i + batch]], dtype=np.float32))[0]
                 for i in range(0, len(ts.frames), batch)]
        ts.bank = np.concatenate(parts).astype(np.float32)


def resolve_spec(lidar: str | dict[str, Any]) -> LidarSpec:
    """A LidarSpec from a preset name or a dict of its fields."""
    return LidarSpec.from_dict(lidar) if isinstance(lidar, dict) else get_preset(lidar)


def resolve_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


def load_split(root: str, spec: LidarSpec, cache_dir: Path, progress: bool) -> list[CachedSequence]:
    return [cache_sequence(p, spec, cache_dir, progress=progress) for p in find_sequences(root)]


def subsample(seq: CachedSequence, max_frames: int) -> CachedSequence:
    """The first ``max_frames`` frames of a sequence (0 = all); keeps the protocol's frame order."""
    if max_frames <= 0 or len(seq) <= max_frames:
        return seq
    return CachedSequence(seq.name, seq.ranges[:max_frames], seq.poses[:max_frames], seq.spec, seq.meta)


def validate(encoder: NetEncoder, val: list[CachedSequence], config: TrainConfig) -> dict[str, float]:
    """Recall@1 / Recall@1% on the validation split (``config.val_criterion``, cached ground truth)."""
    from model.evaluation import EvalConfig, evaluate_scorer, ground_truth
    from model.evaluation.scorers import NetworkScorer

    eval_cfg = EvalConfig(exclusion=config.val_exclusion, delta=config.delta, criterion=config.val_criterion,
                          distance_threshold=config.val_distance_m)
    r1, r1p, count = 0.0, 0.0, 0
    for seq in val:
        gt = ground_truth(seq, eval_cfg, Path(config.cache_dir), progress=config.progress)
        scorer = NetworkScorer(encoder, seq, eval_cfg, name=config.name, progress=False)
        res = evaluate_scorer(scorer, seq, gt, eval_cfg, with_yaw=False, progress=False)
        if res.queries_with_match:
            r1 += res.recall_at_1 * res.queries_with_match
            r1p += res.recall_at_1pct * res.queries_with_match
            count += res.queries_with_match
    if count == 0:
        return {"val_recall_at_1": math.nan, "val_recall_at_1pct": math.nan, "val_queries": 0}
    return {"val_recall_at_1": r1 / count, "val_recall_at_1pct": r1p / count, "val_queries": count}


def load_training_state(state_path: Path, config: TrainConfig, device: str) -> dict[str, Any] | None:
    """The resumable state in ``last.pt`` (None for a fresh run), refused when it cannot continue this config.

    A run resumed with another ``ema_decay`` would compare validation scores of two kinds of model (the
    average and the raw weights) when choosing ``best.pt``, so any change of it is an error."""
    import torch

    if not state_path.exists():
        return None
    state = torch.load(state_path, map_location=device, weights_only=False)
    if state.get("format") != STATE_FORMAT:
        raise ValueError(f"{state_path} is not a training state file")
    had_average = state.get("ema") is not None
    saved_decay = state.get("ema_decay", "unrecorded")  # older files: only the average's presence tells
    if had_average != (config.ema_decay > 0) or saved_decay not in ("unrecorded", config.ema_decay):
        raise ValueError(f"{state_path} was written with ema_decay {saved_decay} (average "
                         f"{'kept' if had_average else 'off'}); this config has {config.ema_decay}. "
                         "Resume it with the same ema_decay")
    return state


def _seed_everything(seed: int) -> np.random.Generator:
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def hardware_string(device: str) -> str:
    import torch

    if device.startswith("cuda"):
        return f"{torch.cuda.get_device_name(0)} (CUDA)"
    return f"CPU {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads"


def batch_loss(config: TrainConfig, dq: torch.Tensor, dr: torch.Tensor, target: torch.Tensor,
               rank_target: torch.Tensor) -> torch.Tensor:
    """The configured loss of one batch: ``target`` is what the overlap losses regress and the triplet losses
    threshold, ``rank_target`` what the listwise term ranks by (the same matrix unless listwise_radius_m)."""
    from model.losses import (
        batch_all_triplet_loss,
        lazy_quadruplet_loss,
        overlap_cosine_loss,
        overlap_listwise_loss,
        overlap_regression_loss,
    )

    if config.loss == "overlap":
        return overlap_regression_loss(dq, dr, target, reduction=config.loss_reduction)
    if config.loss == "overlap_cosine":
        return overlap_cosine_loss(dq, dr, target, reduction=config.loss_reduction)
    if config.loss == "overlap_listwise":
        return overlap_cosine_loss(dq, dr, target, reduction=config.loss_reduction) + (
            config.listwise_weight * overlap_listwise_loss(
                dq, dr, rank_target, config.listwise_temperature, exclude_diagonal=dq is dr))
    if config.loss == "triplet_all":
        return batch_all_triplet_loss(dq, dr, target)
    return lazy_quadruplet_loss(dq, dr, target)


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    first_losses: list[float]
    last_losses: list[float]
    best: dict[str, Any]
    wall_seconds: float


def train(config: TrainConfig) -> TrainResult:
    """Run (or resume) a training run; see the module docstring for what it writes."""
    import torch
    from tqdm import tqdm

    from model.cctnet import CCTNetConfig, build_model, count_parameters, prepare_input
    from model.checkpoint import save_checkpoint

    if config.threads > 0:
        torch.set_num_threads(config.threads)
    device = resolve_device(config.device)
    rng = _seed_everything(config.seed)
    spec = resolve_spec(config.lidar)
    run_dir = config.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    state_path, best_path, log_path = run_dir / "last.pt", run_dir / "best.pt", run_dir / "log.csv"
    state = load_training_state(state_path, config, device)  # checked before anything is written
    (run_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2))
    cache_dir = Path(config.cache_dir)

    train_seqs = [s for root in config.train
                  for s in load_split(root, config.spec_for(root), cache_dir, config.progress)]
    prepared = [prepare_sequence(s, config, config.progress) for s in train_seqs]
    val_seqs: list[CachedSequence] = []

    def load_val() -> list[CachedSequence]:
        # Loaded at the first validation, waiting if the split is being (re)generated meanwhile.
        if not val_seqs and config.val:
            for root in config.val:
                for seq_dir in find_sequences(root):
                    wait_until_complete(seq_dir, VAL_WAIT_S)
                    val_seqs.append(subsample(cache_sequence(seq_dir, config.spec_for(root), cache_dir,
                                                             progress=False), config.val_max_frames))
        return val_seqs

    model_cfg = CCTNetConfig.from_dict({"height": spec.beams, "width": spec.width, **config.model})
    net = build_model(model_cfg).to(device)
    optimiser = torch.optim.Adam(parameter_groups(net, config), lr=config.lr)
    sampler = BatchSampler(prepared, config, rng)
    encoder = NetEncoder(net, spec, device, config.name)

    if config.init_from and state is None:
        from model.checkpoint import load_model

        load_start_weights(net, model_cfg, load_model(config.init_from, device=device), config.init_from)
    # The averaged weights are what validation scores and best.pt holds; without EMA, the weights themselves.
    ema_net = copy.deepcopy(net).eval() if config.ema_decay > 0 else None
    selected_net = ema_net if ema_net is not None else net
    val_encoder = NetEncoder(selected_net, spec, device, config.name)
    start_step, wall_before, best = 0, 0.0, {"val_recall_at_1": -1.0}
    if state is not None:
        net.load_state_dict(state["net"])
        if ema_net is not None:
            ema_net.load_state_dict(state["ema"])
        optimiser.load_state_dict(state["optimiser"])
        start_step, wall_before, best = state["step"], state["wall_seconds"], state["best"]
        sampler.rng = np.random.default_rng()
        sampler.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        for ts, bank in zip(prepared, state.get("banks") or [], strict=False):
            ts.bank = bank
    new_log = not log_path.exists() or start_step == 0
    log_file = log_path.open("w" if new_log else "a", newline="")
    log = csv.writer(log_file)
    if new_log:
        log.writerow(["step", "loss", "seconds", "val_recall_at_1", "val_recall_at_1pct"])

    def meta(step: int, wall: float, metrics: dict[str, Any]) -> dict[str, Any]:
        return {"name": "cctnet" if model_cfg.arch == "cctnet" else model_cfg.arch, "run": config.name,
                "steps": step, "wall_seconds": round(wall, 1), "hardware": hardware_string(device),
                "seed": config.seed, "loss": config.loss, "train_data": config.train, "val_data": config.val,
                "train_frames": int(sum(len(s.frames) for s in prepared)), "batch": config.batch,
                "lr": config.lr, "parameters": count_parameters(net), "val_metrics": metrics,
                "train_config": config.to_dict()}

    def save_state(step: int, wall: float) -> None:
        tmp = state_path.with_suffix(".tmp")
        torch.save({"format": STATE_FORMAT, "net": net.state_dict(), "optimiser": optimiser.state_dict(),
                    "step": step, "wall_seconds": wall, "best": best, "rng": sampler.rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state(), "ema_decay": config.ema_decay,
                    "ema": ema_net.state_dict() if ema_net is not None else None,
                    "banks": [ts.bank for ts in prepared] if config.hard_share > 0 else None}, tmp)
        tmp.replace(state_path)

    def run_validation(step: int, wall: float) -> dict[str, Any]:
        nonlocal best
        if not load_val():
            save_checkpoint(best_path, selected_net, spec, meta(step, wall, {}))
            return {}
        scores = validate(val_encoder, val_seqs, config)
        key = (scores["val_recall_at_1"], scores["val_recall_at_1pct"])
        if not math.isnan(key[0]) and key > (best["val_recall_at_1"], best.get("val_recall_at_1pct", -1.0)):
            best = {**scores, "step": step}
            save_checkpoint(best_path, selected_net, spec, meta(step, wall, scores))
            (run_dir / "val.json").write_text(json.dumps(best, indent=2))
        return scores

    losses: list[float] = []
    t0 = time.perf_counter()
    step = start_step
    net.train()
    bar = tqdm(total=config.steps, initial=start_step, desc=f"train {config.name}", unit="step",
               disable=not config.progress)
    try:
        while step < config.steps:
            if config.hard_share > 0 and (step % config.hard_refresh_every == 0 or prepared[0].bank is None):
                refresh_banks(encoder, prepared, BANK_BATCH)
            for group in optimiser.param_groups:
                group["lr"] = learning_rate(config, step) * group[LR_FACTOR]
            q_img, r_img, overlap, full_overlap = sampler.sample()
            x = prepare_input(np.concatenate([q_img, r_img]), model_cfg.range_scale).to(device)
            desc = net(x)
            # Only listwise_radius_m gives the listwise term its own target; otherwise it is the overlap.
            ranking = sampler.last_ranking() if config.listwise_radius_m > 0 else full_overlap
            if config.pairs == "all" and config.loss not in TRIPLET_LOSSES:
                dq, dr, target = desc, desc, torch.from_numpy(full_overlap).to(device)
                rank_target = torch.from_numpy(ranking).to(device)
            else:
                dq, dr = desc[: config.batch], desc[config.batch:]
                target = torch.from_numpy(overlap).to(device)
                rank_target = torch.from_numpy(ranking[: config.batch, config.batch:]).to(device)
            loss = batch_loss(config, dq, dr, target, rank_target)
            if config.hard_share > 0:
                sampler.update_bank(desc.detach().float().cpu().numpy())
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            if ema_net is not None:
                update_ema(ema_net, net, config.ema_decay)
            step += 1
            value = float(loss.detach())
            losses.append(value)
            wall = wall_before + time.perf_counter() - t0
            row: list[Any] = [step, f"{value:.6f}", f"{wall:.1f}", "", ""]
            if config.val_every and (step % config.val_every == 0 or step == config.steps):
                scores = run_validation(step, wall)
                if scores:
                    row[3:] = [f"{scores['val_recall_at_1']:.4f}", f"{scores['val_recall_at_1pct']:.4f}"]
            log.writerow(row)
            if step in config.snapshot_steps and best_path.exists():
                shutil.copyfile(best_path, run_dir / f"best_step{step}.pt")
            bar.update(1)
            bar.set_postfix(loss=f"{value:.4f}", best_val_r1=f"{best['val_recall_at_1']:.3f}")
            if step % config.checkpoint_every == 0:
                log_file.flush()
                save_state(step, wall)
            if config.max_minutes and wall - wall_before > config.max_minutes * 60:
                break
    finally:
        bar.close()
        wall = wall_before + time.perf_counter() - t0
        save_state(step, wall)
        log_file.close()
    if not best_path.exists():
        run_validation(step, wall)
    plot_log(log_path, run_dir / "loss.png", config.name)
    head = losses[: min(len(losses), 10)]
    tail = losses[-min(len(losses), 10):]
    return TrainResult(run_dir, step, head, tail, best, wall)


def read_log(log_path: Path) -> tuple[list[int], list[float], list[int], list[float]]:
    """A run's CSV log as (steps, losses, validated steps, validation Recall@1 at those steps)."""
    steps, losses, val_steps, val_recall = [], [], [], []
    with Path(log_path).open() as fh:
        for row in csv.DictReader(fh):
            steps.append(int(row["step"]))
            losses.append(float(row["loss"]))
            if row["val_recall_at_1"]:
                val_steps.append(int(row["step"]))
                val_recall.append(float(row["val_recall_at_1"]))
    return steps, losses, val_steps, val_recall


def plot_log(log_path: Path, png: Path, title: str) -> Path:
    """Loss curve (and validation Recall@1) from a run's CSV log."""
    from model import plots

    steps, losses, val_steps, val_recall = read_log(log_path)
    return plots.loss_curve(steps, losses, png, f"training loss - {title}", val_steps, val_recall)


FP16_MIN_COSINE: float = 0.999


def ship_checkpoint(source: Path, target: Path, extra_meta: dict[str, Any], check_images: np.ndarray,
                    half: bool = True) -> dict[str, Any]:
    """Copy a selected checkpoint to the shipped location with its metadata, optionally as fp16.

    fp16 storage is kept only if every descriptor of ``check_images`` stays within cosine
    ``FP16_MIN_COSINE`` of the fp32 model's; otherwise the file is written in fp32.

    Returns:
        {"sha256", "half", "min_cosine", "bytes"}.
    """
    from model.checkpoint import load_model, save_checkpoint

    model = load_model(source)
    meta = {**model.meta, **extra_meta}
    reference = model.encode(check_images)[0]
    min_cos = 1.0
    if half:
        sha = save_checkpoint(target, model.net, model.spec, meta, half=True)
        shipped = load_model(target).encode(check_images)[0]
        norms = np.linalg.norm(reference, axis=1) * np.linalg.norm(shipped, axis=1)
        cos = (reference * shipped).sum(1) / norms
        min_cos = float(cos.min())
        half = min_cos >= FP16_MIN_COSINE
    if not half:
        sha = save_checkpoint(target, model.net, model.spec, meta, half=False)
    return {"sha256": sha, "half": half, "min_cosine": min_cos, "bytes": Path(target).stat().st_size}
