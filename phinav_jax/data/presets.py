"""Dataset presets: `tiny` (tests, seconds), `small` (a laptop or this CPU), `r2r` (R2R-CE's sizes).

`r2r` mirrors R2R-CE (Krantz et al. 2020): 10,819 / 778 / 1,839 episodes in train / val_seen /
val_unseen, 61 train scenes and 11 unseen ones, three instructions per path, paths mostly 5-20 m
with a mean near 9.9 m; its test split has R2R-CE's test size, 3,408 episodes in 18 scenes.

`test` (issue 42) is the untouched split: houses of their own that no run, asset or development
choice has seen (`val_unseen` is the development split). Its houses and paths come after the
others in the builder's seed streams, so adding it left train/val_seen/val_unseen as they were.
"""

from __future__ import annotations

import dataclasses

from phinav_jax.scenes.generator import HouseConfig


@dataclasses.dataclass(frozen=True)
class Preset:
    name: str
    train_scenes: int
    unseen_scenes: int
    episodes: dict[str, int]  # split -> number of episodes (instructions); 3 per path
    path_length: tuple[float, float]  # geodesic range of sampled paths, metres
    path_mean: float  # target mean geodesic length
    path_std: float
    house: HouseConfig
    instructions_per_path: int = 3
    test_scenes: int = 0  # houses of the test split, seen by nothing else


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        name="tiny", train_scenes=2, unseen_scenes=1,
        episodes={"train": 18, "val_seen": 6, "val_unseen": 6, "test": 6},
        path_length=(2.0, 7.0), path_mean=4.0, path_std=1.5,
        house=HouseConfig(rows=(1, 2), cols=(2, 2), room_size=(3.4, 4.0), objects_per_room=(1, 2)),
        test_scenes=1,
    ),
    "small": Preset(
        name="small", train_scenes=10, unseen_scenes=4,
        episodes={"train": 900, "val_seen": 90, "val_unseen": 180, "test": 1000},
        path_length=(3.0, 14.0), path_mean=7.0, path_std=2.5,
        house=HouseConfig(rows=(2, 2), cols=(2, 3)), test_scenes=10,
    ),
    "r2r": Preset(
        name="r2r", train_scenes=61, unseen_scenes=11,
        episodes={"train": 10819, "val_seen": 778, "val_unseen": 1839, "test": 3408},
        path_length=(5.0, 20.0), path_mean=10.2, path_std=3.2,
        house=HouseConfig(rows=(2, 3), cols=(3, 4)), test_scenes=18,
    ),
}


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name]
