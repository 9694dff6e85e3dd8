"""Stage II's output file, ``avatar.pt``: the trained H3GA that ``dwg-export --run`` turns into a .usdz.

Layout (a torch.save'd dict of tensors and plain values, read with ``weights_only=True``):
    format        "dwg.stage2.avatar"
    version       1
    state_dict    H3GA.state_dict() (free Gaussians, mesh-bound ones, hand betas, field, NRDeform)
    num_free      N
    parts         the mesh-bound parts, in order
    field_kwargs  NGPField constructor arguments (from field.pt)
    nrdeform      NRDeformConfig as a dict; centre (3,): NRDeform's encoding centre (the pelvis)
    body          the body record of field.pt (dwg.train.canonical): the model, canonical pose, transl
    config        the resolved Stage II config (plain dict)
    step          the step it was saved at

``load_avatar(run_dir, body)`` rebuilds the H3GA on ``body`` after checking it is the recorded model.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dwg.train.checkpoint import safe_torch_load
from dwg.usd import DwgError

FORMAT = "dwg.stage2.avatar"
VERSION = 1
FILE = "avatar.pt"


class AvatarFileError(DwgError):
    """avatar.pt is missing, unreadable or foreign (the message names the file and the fix)."""


def save_avatar(path, system) -> Path:
    """Write ``avatar.pt`` for a ``dwg.train.stage2.Stage2System`` (temporary name, then rename)."""
    from dwg.train.config import to_dict
    from dwg.train.run import save_torch

    m = system.model
    payload = {"format": FORMAT, "version": VERSION,
               "state_dict": {k: v.detach().cpu() for k, v in m.state_dict().items()},
               "num_free": m.num_free, "parts": list(m.parts), "field_kwargs": dict(system.field_kwargs),
               "nrdeform": to_dict(m.nrdeform.cfg), "centre": m.nrdeform.centre.detach().cpu(),
               "body": dict(system.body_record), "config": to_dict(system.cfg), "step": int(system.cfg.steps)}
    return save_torch(Path(path), payload, "avatar file", AvatarFileError)


def read_avatar_file(run) -> dict:
    """The checked payload of RUN/avatar.pt (or the file itself)."""
    p = Path(run)
    if p.is_dir():
        p = p / FILE
    if not p.is_file():
        raise AvatarFileError.at(p, "avatar", "no Stage II avatar here",
                                 f"train it first (dwg-train --out {Path(run)} --stage 2)")
    data = safe_torch_load(p, field="avatar", fix="pass the run directory dwg-train --stage 2 wrote",
                           error=AvatarFileError)
    if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("version") != VERSION:
        raise AvatarFileError.at(p, "avatar", f"not a version-{VERSION} Stage II avatar file",
                                 "re-run Stage II with this dwg")
    data["path"] = str(p)
    return data


def load_avatar(run, body):
    """(H3GA in eval mode, payload) from a run directory, rebuilt on ``body`` (checked against the record)."""
    from dwg.train.avatar.h3ga import H3GA
    from dwg.train.avatar.nrdeform import NRDeform, NRDeformConfig
    from dwg.train.canonical import check_body
    from dwg.train.nerf.field import NGPField

    data = read_avatar_file(run)
    if data["body"]:
        check_body(data["body"], body, data["path"])
    nd = dict(data["nrdeform"])
    cfg = NRDeformConfig(**nd)
    N = int(data["num_free"])
    J = int(body.lbs_weights.shape[1])
    pose = np.asarray(data["body"].get("canonical_pose", np.zeros(63)))
    transl = np.asarray(data["body"].get("transl", np.zeros(3)))
    model = H3GA(body, NGPField(**data["field_kwargs"]), np.zeros((N, 3), np.float32), np.zeros((N, J), np.float32),
                 NRDeform(cfg, centre=data["centre"]), pose, transl, tuple(data["parts"]))
    try:
        model.load_state_dict(data["state_dict"])
    except RuntimeError as exc:
        raise AvatarFileError.at(data["path"], "state_dict", f"does not fit the model ({str(exc)[:120]})",
                                 "re-run Stage II with this dwg") from None
    return model.eval(), data
