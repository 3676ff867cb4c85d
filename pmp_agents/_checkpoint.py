"""Saving and loading NeuralPMP: the zip's format check and the problem it is tied to."""

from __future__ import annotations

import io
import json
import pathlib
import zipfile
from typing import Any

__all__ = ["FORMAT_KEY", "FORMAT_VERSION", "check_compatible", "problem_spec", "validate_zip"]

FORMAT_KEY = "neural_pmp_format"
FORMAT_VERSION = 3


def problem_spec(problem: Any) -> dict[str, Any]:
    """What a saved model records of its problem (rebuilt by ``load`` without an env)."""
    return {"spec_id": problem.spec_id, "config": dict(problem.config())}


def check_compatible(saved: dict[str, Any], given: dict[str, Any]) -> None:
    """Refuse an env of another problem or another ``(T, dt)`` than the saved model's."""
    if saved["spec_id"] != given["spec_id"]:
        raise ValueError(
            f"this model was trained on {saved['spec_id']} but the env's problem is "
            f"{given['spec_id']}. To fix, pass an env of the same problem."
        )
    for key in ("horizon", "dt"):
        a, b = saved["config"].get(key), given["config"].get(key)
        if a is not None and b is not None and abs(float(a) - float(b)) > 1e-12:
            raise ValueError(
                f"this model was trained with {key}={a} but the env has {key}={b}; a "
                "NeuralPMP model is tied to its (T, dt) time grid. To fix, make the env with "
                f"{key}={a} (gymnasium.make(id, horizon=..., dt=...)) or train a new model."
            )


def validate_zip(path: Any) -> dict[str, Any]:
    """The ``data`` entry of a NeuralPMP zip of this format, or a clear error."""
    where = path if isinstance(path, (str, pathlib.Path)) else "<buffer>"
    if isinstance(path, (str, pathlib.Path)):
        p = pathlib.Path(path)
        if not p.exists() and p.with_suffix(".zip").exists():
            p = p.with_suffix(".zip")
        if not p.exists():
            raise FileNotFoundError(f"no model file at {where!s}.")
        source: Any = p
    else:
        source = path
    try:
        with zipfile.ZipFile(source) as archive:
            names = archive.namelist()
            if "data" not in names:
                raise ValueError(
                    f"{where!s} is a zip but not an SB3 model (no 'data' entry; entries: "
                    f"{names[:5]})."
                )
            data = json.loads(archive.read("data").decode("utf-8"))
    except zipfile.BadZipFile as err:
        raise ValueError(
            f"{where!s} is not a valid zip file (corrupted or not a saved model): {err}. To fix, "
            "pass a file written by NeuralPMP.save."
        ) from err
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{where!s}: the model's 'data' entry is corrupted ({err}).") from err
    finally:
        if isinstance(path, io.BufferedIOBase):
            path.seek(0)
    if data.get(FORMAT_KEY) is None or data.get("algorithm_name") != "NeuralPMP":
        policy = data.get("policy_class", {})
        name = policy.get("__module__", "?") if isinstance(policy, dict) else "?"
        raise ValueError(
            f"{where!s} was not saved by NeuralPMP (its policy comes from {name}); load it with "
            "the algorithm that saved it."
        )
    if data[FORMAT_KEY] != FORMAT_VERSION:
        raise ValueError(
            f"{where!s} was saved in NeuralPMP format {data[FORMAT_KEY]}; this version reads "
            f"format {FORMAT_VERSION}. Format 1 (pmp-agents 0.1) acted with the true f_u and had "
            "other nets (time-conditioned adjoint, no learned input gain); format 2 lacks the "
            "data-fitted control span that format 3 trains and acts with. They cannot be "
            "converted. To fix, retrain with this version (or load it with the version that "
            "saved it)."
        )
    return data
