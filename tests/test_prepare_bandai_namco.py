"""The whole Bandai-Namco copy converted with the shipped map (slow: about 1.5 min on 2 cores).

Checks the issue's real-data promises on every clip: converted or reported, feet on the floor,
first frame at the origin facing +Z, target bone lengths, and recovery equal to the retargeted
source within 1 mm.
"""

import json

import numpy as np
import pytest

from dcmotion.data import HumanML3DFolder, Text2MotionDataset
from dcmotion.io.retarget import bvh_to_t2m_joints
from dcmotion.motion import T2M, canonicalize_joints
from dcmotion.prepare.bandai_namco import find_parts, list_clips, prepare_bandai_namco
from tests.conftest import BANDAI_NAMCO, require

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    require(BANDAI_NAMCO / "Bandai-Namco-Research-Motiondataset-1.tar.xz")
    cache = tmp_path_factory.mktemp("bn_cache")
    out = tmp_path_factory.mktemp("bn_out")
    report = prepare_bandai_namco(BANDAI_NAMCO, out, cache=cache, progress=False)
    return report, out, cache


def test_every_clip_converted_or_reported(built):
    report, out, cache = built
    clips, _ = list_clips(find_parts(BANDAI_NAMCO, cache))
    assert len(clips) == 2656
    assert len(report.results) == len(clips)
    assert report.ok, report.summary()
    missing = [m for m, _ in report.missing]
    assert any(m.endswith("dataset-1_dance-long_normal_001.json") for m in missing)
    card = json.loads((out / "dataset.json").read_text())
    assert card["clips"] == 2656 and card["license"] == "CC BY-NC 4.0"
    assert len(card["test_unseen_combinations"]) == 4
    # every written clip (a long clip's pieces included) has its source clip's content label
    folder = HumanML3DFolder(out)
    labels = folder.labels()
    assert set(labels) == set(folder.read_split("all")) and len(labels) == card["files"]
    assert set(labels.values()) == set(card["per_content"])
    # the clips of 10 s or more are written as pieces the T2M loaders keep (every kick, slash
    # and dance clip is that long)
    assert card["files"] > card["clips"]
    assert all(
        np.load(out / "new_joint_vecs" / f"{n}.npy", mmap_mode="r").shape[0] < 200 for n in labels
    )
    for label in ("kick", "slash", "dance-short"):
        assert label in {labels[e.clip] for e in Text2MotionDataset(out, "all", seed=0).entries}


def test_canonical_placement_and_skeleton(built):
    _, out, _ = built
    folder = HumanML3DFolder(out)
    parents = list(T2M.parents[1:])
    feet = list(T2M.foot_joints)
    r_hip, l_hip, r_sdr, l_sdr = T2M.face_joints
    worst = {"foot": 0.0, "origin": 0.0, "facing": 0.0, "bones": 0.0}
    for name in folder.read_split("all"):
        j = folder.read_joints(name).astype(np.float64)
        worst["foot"] = max(worst["foot"], j[:, feet, 1].min())
        worst["origin"] = max(worst["origin"], np.abs(j[0, 0, [0, 2]]).max())
        across = j[0, r_hip] - j[0, l_hip] + j[0, r_sdr] - j[0, l_sdr]
        forward = np.cross([0.0, 1.0, 0.0], across)
        forward /= np.linalg.norm(forward)
        # a later piece of a long clip starts in the features' own frame, which follows
        # HumanML3D's time-smoothed facing (as a loader crop does), not the facing of that frame
        if not name[-3:-2] == "_" or name.endswith("_00"):
            worst["facing"] = max(worst["facing"], np.abs(forward - [0, 0, 1]).max())
        bones = np.linalg.norm(j[:, 1:] - j[:, parents], axis=-1)
        worst["bones"] = max(worst["bones"], np.abs(bones - T2M.target_bone_lengths[1:]).max())
    assert worst["foot"] < 0.02, worst  # lowest foot within 2 cm of the floor, every clip
    assert worst["origin"] < 1e-5, worst
    assert worst["facing"] < 1e-4, worst
    assert worst["bones"] < 1e-4, worst


def test_recovery_equals_retargeted_source(built):
    _, out, cache = built
    folder = HumanML3DFolder(out)
    clips, _ = list_clips(find_parts(BANDAI_NAMCO, cache))
    rng = np.random.default_rng(0)
    worst = 0.0
    long = [i for i, c in enumerate(clips) if not folder.motion_path(c.name).is_file()]
    assert long  # the clips written as pieces
    for i in [*rng.choice(len(clips), size=150, replace=False), *long[:5]]:
        clip = clips[i]
        source = canonicalize_joints(bvh_to_t2m_joints(clip.bvh, "bandai_namco"))
        if i in long:  # the first piece starts where the clip starts
            stored = folder.read_joints(f"{clip.name}_00")
            worst = max(worst, np.abs(stored - source[: len(stored)]).max())
        else:
            worst = max(worst, np.abs(folder.read_joints(clip.name) - source[:-1]).max())
    assert worst < 1e-3, worst


def test_splits_and_loader(built):
    _, out, _ = built
    folder = HumanML3DFolder(out)
    train, test = set(folder.read_split("train")), set(folder.read_split("test"))
    unseen = set(folder.read_split("test_unseen"))
    assert not train & test and not train & unseen and not test & unseen
    assert 0.75 < len(train) / (len(folder.read_split("all")) - len(unseen)) < 0.85
    combo = {n: tuple(n.split("_")[1:3]) for n in folder.read_split("all")}
    assert not {combo[n] for n in unseen} & {combo[n] for n in train}
    # the pieces of a long clip stay in the split of their clip
    stem = {
        n: n.rsplit("_", 1)[0]
        if n.rsplit("_", 1)[-1].isdigit() and len(n.rsplit("_", 1)[-1]) == 2
        else n
        for n in folder.read_split("all")
    }
    assert not {stem[n] for n in train} & {stem[n] for n in test | unseen}
    dataset = Text2MotionDataset(out, "test", seed=0)
    assert len(dataset) > 100
    item = dataset[0]
    assert item.motion.shape == (196, 263) and item.caption


#: Labels a rule must tell apart: the rule of the first rejects most clips of the second.
CONFUSABLE = [
    ("walk", "run"),
    ("run", "walk"),
    ("walk-back", "walk"),
    ("walk", "walk-back"),
    ("walk-turn-left", "walk-turn-right"),
    ("walk-turn-right", "walk-turn-left"),
    ("walk-left", "walk-right"),
    ("walk-right", "walk-left"),
    ("raise-up-left-hand", "raise-up-right-hand"),
    ("raise-up-right-hand", "raise-up-left-hand"),
    ("raise-up-both-hands", "raise-up-left-hand"),
    ("wave-right-hand", "raise-up-right-hand"),
    ("wave-left-hand", "raise-up-left-hand"),
    ("wave-both-hands", "raise-up-both-hands"),
    ("bow", "raise-up-both-hands"),
    ("bow", "walk"),
    ("kick", "run"),
    ("kick", "walk"),
    ("punch", "walk"),
    ("bye", "raise-up-right-hand"),
]


def test_every_action_check_accepts_its_own_real_clips_and_rejects_look_alikes(built):
    from dcmotion.evaluation.actions import ACTIONS, describe

    _, out, _ = built
    labels = HumanML3DFolder(out).labels()
    by_label: dict[str, list] = {}
    for name, label in labels.items():
        by_label.setdefault(label, []).append(describe(np.load(out / "new_joints" / f"{name}.npy")))
    assert set(by_label) <= set(ACTIONS), sorted(set(by_label) - set(ACTIONS))

    def rate(rule, label):
        return float(np.mean([ACTIONS[rule].check(d) for d in by_label[label]]))

    for label, clips in by_label.items():
        want = 0.8 if len(clips) >= 100 else 0.6
        assert rate(label, label) >= want, (label, rate(label, label))
    for rule, other in CONFUSABLE:
        assert rate(rule, other) <= 0.2, (rule, other, rate(rule, other))
