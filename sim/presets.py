"""Named simulator presets: ``tiny`` (unit tests), ``demo`` (under a minute), benchmark splits
``train`` (and ``train_sparse``) / ``val`` (and ``val_city``) / ``test``, and the realistic worlds and
sensors ``kitti_like`` (HDL-64E), ``os0_like`` (OS0-64) and ``tiny_real`` (unit tests): irregular facades,
clustered tree crowns, bushes, more poles and parked cars, each sensor's published beam table, density and
power-based losses (``sim.sensor.realistic_sensor``). A preset is a list of sequences;
each names its town, route, movables and sensor configuration and a seed offset, so ``--seed`` changes every
random draw of a preset at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from sim.movables import MovablesConfig
from sim.sensor import SensorConfig, realistic_sensor
from sim.trajectory import RouteConfig
from sim.world import TownConfig

# A "true revisit" in the sidecar: an earlier frame within this radius (metres), driven at least
# REVISIT_EXCLUDE_M metres before (so the frames just behind the car do not count).
REVISIT_RADIUS: float = 5.0
REVISIT_EXCLUDE_M: float = 50.0
# The train_sparse preset: one frame in SPARSE_FRAME_STEP of the train split's rate, in other towns.
SPARSE_FRAME_STEP: int = 3
SPARSE_TOWN_OFFSET: int = 400
SPARSE_SEED_OFFSET: int = 30
# The val_city preset: the test split's sequence in towns 250 (+ 1000 per seed).
VAL_CITY_TOWN: int = 250
VAL_CITY_SEED_OFFSET: int = 25


@dataclass(frozen=True)
class SequenceConfig:
    name: str
    town: TownConfig
    route: RouteConfig
    movables: MovablesConfig = field(default_factory=MovablesConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    town_seed: int = 0
    seed_offset: int = 0


SMALL_TOWN = TownConfig(blocks_x=3, blocks_y=3, block_size=70.0, boundary_dead_ends=1, cul_de_sacs=1,
                        building_width=(6.0, 18.0), building_depth=(6.0, 14.0), dead_end_length=(25.0, 40.0))
CITY = TownConfig()
VAL_TOWN = TownConfig(block_size=80.0)
# Street furniture closer to a real street's (KITTI's residential streets: poles every ~10-25 m, most
# parking taken), irregular facades, clustered crowns, bushes.
REALISM = {"facade_prob": 0.7, "irregular_trees": True, "bush_prob": 0.6, "tree_prob": 0.8,
           "static_parked_prob": 0.6, "pole_spacing": (10.0, 25.0)}
REALISTIC_CITY = replace(CITY, **REALISM)
REALISTIC_SMALL_TOWN = replace(SMALL_TOWN, **REALISM)
# Towns of the realistic presets (+ 1000 per seed), apart from every other preset's.
KITTI_LIKE_TOWN: int = 600
OS0_LIKE_TOWN: int = 700


def _sparse(c: SequenceConfig) -> SequenceConfig:
    """``c`` at one frame in SPARSE_FRAME_STEP: speeds per frame and the frame interval scaled up, and the
    per-frame agent rates too, so that traffic per metre and per second stays that of ``c``."""
    k = SPARSE_FRAME_STEP
    speed = (c.route.speed[0] * k, c.route.speed[1] * k)
    route = replace(c.route, speed=speed, frame_dt=c.route.frame_dt * k)
    rates = tuple(r * k for r in c.movables.agents_per_100_frames)
    return replace(c, route=route, movables=replace(c.movables, agents_per_100_frames=rates),
                   town_seed=c.town_seed + SPARSE_TOWN_OFFSET, seed_offset=c.seed_offset + SPARSE_SEED_OFFSET)


def _preset_table() -> dict[str, list[SequenceConfig]]:
    tiny_route = RouteConfig(legs=("loop", "loop_rev"), loop_blocks=(1, 1), speed=(12.0, 14.0),
                             speed_period=40.0)
    demo_route = RouteConfig(legs=("loop", "loop_rev", "loop"), loop_blocks=(1, 1), speed=(1.8, 2.2))
    # The demo uses the benchmark splits' HDL-64E laser layout, on which the shipped model was trained.
    bench = SensorConfig(beam_layout="hdl64e")
    # Benchmark splits: each sequence in its own town (train towns 100-102, val 200, val_city 250,
    # test 300; train_sparse in towns 500-502).
    train = [
        SequenceConfig("00", CITY, RouteConfig(legs=("loop", "loop_rev")), sensor=bench, town_seed=100,
                       seed_offset=0),
        SequenceConfig("01", CITY, RouteConfig(legs=("loop", "loop")),
                       movables=MovablesConfig(density=1.5), sensor=bench, town_seed=101, seed_offset=1),
        SequenceConfig("02", CITY, RouteConfig(legs=("excursion", "loop_rev"), excursion_length=300.0),
                       movables=MovablesConfig(density=0.6), sensor=bench, town_seed=102, seed_offset=2),
    ]
    test = SequenceConfig("00", CITY, RouteConfig(legs=("loop", "loop_rev", "loop")),
                          movables=MovablesConfig(density=1.2), sensor=bench, town_seed=300, seed_offset=20)
    table = {
        "tiny": [SequenceConfig("00", SMALL_TOWN, tiny_route, sensor=SensorConfig(columns=900), town_seed=1)],
        "demo": [SequenceConfig("00", TownConfig(blocks_x=4, blocks_y=4, block_size=70.0), demo_route,
                                sensor=SensorConfig(beam_layout="hdl64e", columns=1200), town_seed=2)],
        "train": train,
        # The train split's three sequence kinds at a third of the frame rate (3.3 Hz, the same speeds in
        # m/s), in towns of their own (500-502): a town costs a third of the frames. Training reads every
        # 3rd frame of the 10 Hz split anyway, so this buys three times the towns per CPU hour.
        "train_sparse": [_sparse(c) for c in train],
        "val": [SequenceConfig("00", VAL_TOWN, RouteConfig(legs=("loop", "loop_rev")), sensor=bench,
                               town_seed=200, seed_offset=10)],
        "test": [test],
        # Validation drawn like the test split (the town kind, route and traffic of ``test``) in towns of
        # its own (250, plus 1000 per seed). ``val``'s smaller-block towns did not predict test well.
        "val_city": [replace(test, town_seed=VAL_CITY_TOWN, seed_offset=VAL_CITY_SEED_OFFSET)],
        "tiny_real": [SequenceConfig("00", REALISTIC_SMALL_TOWN, tiny_route,
                                     sensor=realistic_sensor("HDL-64E", columns=900), town_seed=3)],
        "kitti_like": [SequenceConfig("00", REALISTIC_CITY, RouteConfig(legs=("loop", "loop_rev")),
                                      sensor=realistic_sensor("HDL-64E"), town_seed=KITTI_LIKE_TOWN,
                                      seed_offset=40)],
        "os0_like": [SequenceConfig("00", REALISTIC_CITY, RouteConfig(legs=("loop", "loop_rev")),
                                    sensor=realistic_sensor("OS0-64"), town_seed=OS0_LIKE_TOWN,
                                    seed_offset=50)],
    }
    # kitti_like at a third of the frame rate (the same speeds in m/s) in towns of its own
    # (KITTI_LIKE_TOWN + SPARSE_TOWN_OFFSET): about 300 frames a town, so that a training mix of many
    # realistic towns fits a CPU budget.
    table["kitti_like_sparse"] = [_sparse(c) for c in table["kitti_like"]]
    return table


PRESET_NAMES: tuple[str, ...] = ("tiny", "demo", "train", "train_sparse", "val", "val_city", "test",
                                 "tiny_real", "kitti_like", "os0_like", "kitti_like_sparse")


def get_sim_preset(name: str) -> list[SequenceConfig]:
    """The sequences of a preset; raises KeyError listing the known names."""
    table = _preset_table()
    if name not in table:
        raise KeyError(f"unknown sim preset {name!r}; known: {', '.join(PRESET_NAMES)}")
    return table[name]
