"""Hostile checkpoints and configs through dwg-train, in one limited child.

Checkpoints whose unpickling would run code (they must be refused and the file they would write
must stay absent), empty, corrupt, foreign and mismatched ones; --set and --config values that are
not YAML, alias bombs, out-of-range counts and learning rates, and --out naming a file.
"""
from __future__ import annotations

import os
import pickle
import zipfile

import numpy as np
import pytest
import torch
from attack_harness import check, run_cases

TRAIN = "dwg.train.cli:main"


class _WritesAFile:
    """Unpickling this calls open(path, "w"): the code a crafted checkpoint would run."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def _checkpoints(root, pwned):
    """{id: (run folder, files to watch)} with a crafted checkpoints/last.pt each."""
    out = {}

    def run(name, make):
        d = os.path.join(root, name)
        os.makedirs(os.path.join(d, "checkpoints"))
        with open(os.path.join(d, "config.yaml"), "w") as f:
            f.write("prompt: a crafted run\n")
        last = os.path.join(d, "checkpoints", "last.pt")
        make(last)
        out[name] = (d, [p for p in (os.path.join(d, "config.yaml"), last) if os.path.isfile(p)])

    run("evil_torch_save", lambda p: torch.save({"step": _WritesAFile(pwned)}, p))
    run("evil_raw_pickle", lambda p: open(p, "wb").write(pickle.dumps({"step": _WritesAFile(pwned)})))
    run("evil_nested", lambda p: torch.save({"field": {"w": torch.zeros(2)}, "rng": [_WritesAFile(pwned)]}, p))
    run("numpy_global", lambda p: torch.save({"step": np.zeros(3)}, p))
    run("empty", lambda p: open(p, "wb").close())
    run("random_bytes", lambda p: open(p, "wb").write(np.random.default_rng(0).bytes(4096)))
    run("zip_not_torch", lambda p: zipfile.ZipFile(p, "w").writestr("a.txt", "hello"))
    run("foreign_tensor", lambda p: torch.save(torch.zeros(3), p))
    run("foreign_list", lambda p: torch.save([1, 2, 3], p))
    from dwg.train.run import CHECKPOINT_FORMAT, CHECKPOINT_VERSION
    tag = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "stage": "stage 1"}
    run("missing_keys", lambda p: torch.save({**tag, "step": 3}, p))
    run("wrong_shapes", lambda p: torch.save({**tag, **{k: torch.zeros(1) for k in ("step", "bad_steps", "consecutive_bad",
                                                                                       "torch_rng")},
                                              "system": {k: {} for k in ("field", "grid", "optim", "gen", "rng")}}, p))

    def truncated(p):
        torch.save({"field": {"w": torch.zeros(1000)}, "step": 1}, p)
        blob = open(p, "rb").read()
        open(p, "wb").write(blob[:len(blob) // 2])
    run("truncated", truncated)
    run("folder", lambda p: os.mkdir(p))
    run("fifo", lambda p: os.mkfifo(p))
    run("dev_zero", lambda p: os.symlink("/dev/zero", p))
    run("absent", lambda p: None)
    return out


def _cases(root):
    ins = os.path.join(root, "in")
    os.makedirs(ins)
    pwned = os.path.join(root, "pwned")
    cases = []

    def train(cid, argv, watch=()):
        cases.append({"id": cid, "cli": TRAIN, "argv": ["--preset", "smoke", "--no-progress"] + list(argv),
                      "folder": root, "watch": list(watch)})

    for cid, (d, watch) in _checkpoints(os.path.join(root, "runs"), pwned).items():
        train("checkpoint_" + cid, ["--out", d, "--resume"], watch)
    new = os.path.join(root, "new_run")
    for cid, item in {
        "set_not_yaml": "prompt=[unclosed", "set_no_equals": "log_every", "log_every_0": "log_every=0",
        "num_levels_0": "nerf.num_levels=0", "lr_nan": "optim.lr_grid=.nan", "lr_inf": "optim.lr_mlp=.inf",
        "lr_negative": "optim.lr_grid=-1", "lr_text": "optim.lr_grid=fast", "unknown_key": "nerf.num_levelz=3",
        "section_as_value": "nerf=3", "table_size_huge": "nerf.log2_table_size=40",
        "resolution_huge": "resolution_schedule=[[0, 100000]]", "schedule_not_from_0": "resolution_schedule=[[5, 64]]",
        "grid_huge": "march.grid_resolution=100000", "steps_negative": "sds_steps=-1", "bool_as_int": "log_every=true",
        "python_tag": "prompt=!!python/object/apply:os.system ['touch " + pwned + "']",
        "set_alias_bomb": "prompt=[&a0 [x, x, x, x, x, x, x, x], " + ", ".join(
            f"&a{i} [{', '.join([f'*a{i - 1}'] * 8)}]" for i in range(1, 10)) + "]",
        "device_tpu": "device=tpu", "background_green": "background=green", "eps_nan": "optim.eps=.nan",
        "bad_steps_0": "max_consecutive_bad_steps=0", "betas_short": "optim.betas=[0.9]",
    }.items():
        train("set_" + cid, ["--out", new, "--prompt", "x", "--set", item])
    bomb = os.path.join(ins, "bomb.yaml")
    with open(bomb, "w") as f:
        f.write("a: &a [x, x, x, x, x, x, x, x, x]\n")
        for i in range(1, 12):
            f.write(f"{chr(97 + i)}: &{chr(97 + i)} [{', '.join(['*' + chr(96 + i)] * 9)}]\n")
    configs = {"alias_bomb": bomb}

    def write(name, blob):
        configs[name] = os.path.join(ins, name + ".yaml")
        open(configs[name], "wb").write(blob)
    write("huge", b"# pad\n" * 400_000)
    write("not_utf8", b"prompt: \xff\xfe\n")
    write("top_level_list", b"- 1\n- 2\n")
    write("python_object", f"prompt: !!python/object/apply:os.system ['touch {pwned}']\n".encode())
    write("syntax_error", b"prompt: [\n")
    write("deep_nesting", b"a: " + b"[" * 5000 + b"]" * 5000 + b"\n")
    write("unknown_key", b"nerf:\n  num_levelz: 3\n")
    write("nan_lr", b"optim:\n  lr_grid: .nan\n")
    fifo = os.path.join(ins, "fifo.yaml")
    os.mkfifo(fifo)
    configs.update(fifo=fifo, dev_zero="/dev/zero", folder=ins, missing=os.path.join(ins, "missing.yaml"))
    for cid, path in configs.items():
        train("config_" + cid, ["--out", new, "--prompt", "x", "--config", path],
              [path] if os.path.isfile(path) else [])
    a_file = os.path.join(ins, "a_file")
    open(a_file, "w").write("keep me")
    for cid, argv in {"out_is_file": ["--out", a_file, "--prompt", "x"], "out_empty": ["--out", "", "--prompt", "x"],
                      "no_prompt": ["--out", new], "resume_nothing": ["--out", new, "--resume"],
                      "preset_unknown": ["--out", new, "--prompt", "x", "--preset", "nope"],
                      "stage_3": ["--out", new, "--prompt", "x", "--stage", "3"],
                      "no_out": ["--prompt", "x"], "unknown_option": ["--out", new, "--frobnicate"]}.items():
        train(cid, argv, [a_file])
    return cases, pwned


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    cases, pwned = _cases(str(tmp_path_factory.mktemp("attack_train")))
    return cases, pwned, run_cases(cases, mem_gib=8.0)


def test_every_bad_training_input_is_one_line_exit_2_and_writes_nothing(results):
    cases, pwned, res = results
    assert len(cases) >= 50
    assert not os.path.exists(pwned), "a crafted checkpoint or config ran code"
    failures = {}
    for c in cases:
        try:
            check(res[c["id"]], "dwg-train")
        except AssertionError as e:
            failures[c["id"]] = str(e)[:300]
    assert not failures, "\n".join(f"{k}: {v}" for k, v in failures.items())


def test_refusals_name_the_problem(results):
    _, _, res = results
    expect = {"checkpoint_evil_torch_save": "needs code to load", "checkpoint_evil_raw_pickle": "needs code to load",
              "checkpoint_numpy_global": "needs code to load", "checkpoint_fifo": "not a regular file",
              "checkpoint_empty": "is empty", "checkpoint_missing_keys": "missing from the checkpoint",
              "checkpoint_wrong_shapes": "does not fit", "config_alias_bomb": "aliases",
              "set_log_every_0": "log_every", "set_num_levels_0": "nerf.num_levels", "set_lr_nan": "finite",
              "out_is_file": "not a folder", "config_huge": "larger than"}
    wrong = {k: res[k]["stderr"] for k, v in expect.items() if v not in res[k]["stderr"]}
    assert not wrong, wrong
