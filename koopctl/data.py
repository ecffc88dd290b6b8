"""Trajectory data sets: storage, split by trajectory, snapshot matrices, npz and pandas."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from ._validation import ShapeError, as_2d, check_positive_int

__all__ = ["Dataset"]

_NPZ_FORMAT = 1


class Dataset:
    """A list of trajectories of a controlled system.

    Trajectory ``i`` has states ``states[i]`` of shape (T_i + 1, n) and inputs ``inputs[i]`` of
    shape (T_i, m): ``inputs[i][t]`` drives ``states[i][t]`` to ``states[i][t + 1]``.

    Build one with :meth:`from_trajectories` (or :func:`koopctl.collect`); do not call the
    constructor with unchecked data.

    Attributes
    ----------
    states : list of ndarray, each (T_i + 1, n)
    inputs : list of ndarray, each (T_i, m)
    episode_ids : ndarray of int, (n_trajectories,)
    meta : dict
        Free-form JSON-serialisable description (environment, seed, collection parameters).
    """

    def __init__(
        self,
        states: list[np.ndarray],
        inputs: list[np.ndarray],
        episode_ids: np.ndarray,
        meta: dict[str, Any],
    ) -> None:
        self.states = states
        self.inputs = inputs
        self.episode_ids = episode_ids
        self.meta = meta

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_trajectories(
        cls,
        states: Sequence[Any],
        inputs: Sequence[Any],
        episode_ids: Optional[Sequence[int]] = None,
        meta: Optional[dict[str, Any]] = None,
    ) -> "Dataset":
        """Build a data set from lists of state and input trajectories.

        Parameters
        ----------
        states : sequence of array_like, each (T_i + 1, n)
        inputs : sequence of array_like, each (T_i, m)
        episode_ids : sequence of int, optional
            One id per trajectory; ``0 .. n_trajectories - 1`` by default.
        meta : dict, optional
            JSON-serialisable description kept with the data.

        Raises
        ------
        ShapeError
            Mismatched lengths or widths, or an empty list.
        ValueError
            NaN or inf anywhere.
        """
        if isinstance(states, np.ndarray) and states.ndim == 2:
            states = [states]
        if isinstance(inputs, np.ndarray) and inputs.ndim == 2:
            inputs = [inputs]
        if len(states) == 0:
            raise ShapeError("a Dataset needs at least one trajectory, got none")
        if len(states) != len(inputs):
            raise ShapeError(
                f"got {len(states)} state trajectories but {len(inputs)} input trajectories"
            )
        S, U = [], []
        n = m = None
        for i, (x, u) in enumerate(zip(states, inputs)):
            x = as_2d(x, f"states[{i}]", n_cols=n, min_rows=2)
            u = np.asarray(u, dtype=np.float64)
            if u.ndim == 1:
                u = u[:, None]
            u = as_2d(u, f"inputs[{i}]", n_cols=m, min_rows=1)
            n, m = x.shape[1], u.shape[1]
            if x.shape[0] != u.shape[0] + 1:
                raise ShapeError(
                    f"trajectory {i}: states must have one row more than inputs, "
                    f"found {x.shape[0]} states and {u.shape[0]} inputs"
                )
            S.append(x)
            U.append(u)
        ids = np.arange(len(S)) if episode_ids is None else np.asarray(episode_ids, dtype=int)
        if ids.shape != (len(S),):
            raise ShapeError(f"episode_ids: expected ({len(S)},), found {ids.shape}")
        return cls(S, U, ids, dict(meta or {}))

    # ------------------------------------------------------------------ properties
    @property
    def n_state(self) -> int:
        """Width n of a state."""
        return self.states[0].shape[1]

    @property
    def n_input(self) -> int:
        """Width m of an input."""
        return self.inputs[0].shape[1]

    @property
    def n_trajectories(self) -> int:
        """Number of trajectories."""
        return len(self.states)

    @property
    def n_transitions(self) -> int:
        """Total number of (x_t, u_t, x_{t+1}) triples."""
        return int(sum(u.shape[0] for u in self.inputs))

    def __len__(self) -> int:
        return self.n_trajectories

    def __repr__(self) -> str:
        return (
            f"Dataset({self.n_trajectories} trajectories, {self.n_transitions} transitions, "
            f"n={self.n_state}, m={self.n_input})"
        )

    # ------------------------------------------------------------------ views
    def snapshots(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stack all transitions.

        Returns
        -------
        X : ndarray, (n_transitions, n)
            States x_t.
        U : ndarray, (n_transitions, m)
            Inputs u_t.
        Y : ndarray, (n_transitions, n)
            Successor states x_{t+1}.
        """
        X = np.concatenate([x[:-1] for x in self.states])
        Y = np.concatenate([x[1:] for x in self.states])
        U = np.concatenate(self.inputs)
        return X, U, Y

    def subset(self, indices: Sequence[int]) -> "Dataset":
        """The trajectories at ``indices``, as a new Dataset sharing nothing mutable."""
        idx = [int(i) for i in indices]
        if not idx:
            raise ShapeError("subset: no trajectories selected")
        return Dataset(
            [self.states[i].copy() for i in idx],
            [self.inputs[i].copy() for i in idx],
            self.episode_ids[idx].copy(),
            dict(self.meta),
        )

    def split(
        self, fractions: Sequence[float] = (0.7, 0.15, 0.15), seed: int = 0
    ) -> tuple["Dataset", ...]:
        """Split by trajectory into parts of the given fractions (train/validation/test).

        Trajectories are shuffled with ``seed``; each part gets at least one trajectory, so the
        data set needs at least as many trajectories as parts.

        Raises
        ------
        ValueError
            Fractions not positive or not summing to 1, or too few trajectories.
        """
        fr = np.asarray(fractions, dtype=float)
        if fr.ndim != 1 or fr.size < 1 or np.any(fr <= 0) or not np.isclose(fr.sum(), 1.0):
            raise ValueError(f"fractions must be positive and sum to 1, got {list(fractions)}")
        k = self.n_trajectories
        if k < fr.size:
            raise ValueError(f"cannot split {k} trajectories into {fr.size} non-empty parts")
        order = np.random.default_rng(seed).permutation(k)
        counts = np.floor(fr * k).astype(int)
        counts = np.maximum(counts, 1)
        while counts.sum() > k:
            counts[np.argmax(counts)] -= 1
        rema = fr * k - counts
        while counts.sum() < k:
            j = int(np.argmax(rema))
            counts[j] += 1
            rema[j] = -np.inf
        edges = np.concatenate([[0], np.cumsum(counts)])
        return tuple(self.subset(order[edges[i]: edges[i + 1]]) for i in range(fr.size))

    def head(self, n_transitions: int) -> "Dataset":
        """The first ``n_transitions`` transitions, trajectory by trajectory (for learning curves)."""
        n_transitions = check_positive_int(n_transitions, "n_transitions")
        S, U, ids = [], [], []
        left = n_transitions
        for x, u, e in zip(self.states, self.inputs, self.episode_ids):
            if left <= 0:
                break
            t = min(left, u.shape[0])
            S.append(x[: t + 1].copy())
            U.append(u[:t].copy())
            ids.append(e)
            left -= t
        return Dataset(S, U, np.asarray(ids, dtype=int), dict(self.meta))

    @staticmethod
    def concatenate(parts: Sequence["Dataset"]) -> "Dataset":
        """Join data sets with the same widths."""
        parts = list(parts)
        if not parts:
            raise ShapeError("concatenate: no data sets given")
        S = [x for p in parts for x in p.states]
        U = [u for p in parts for u in p.inputs]
        return Dataset.from_trajectories(S, U, np.concatenate([p.episode_ids for p in parts]),
                                         dict(parts[0].meta))

    # ------------------------------------------------------------------ io
    def save(self, path: str | os.PathLike) -> Path:
        """Write the data set to a ``.npz`` file (atomically: a temporary file, then a rename)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        lengths = np.array([u.shape[0] for u in self.inputs], dtype=int)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(
            tmp,
            format=np.array(_NPZ_FORMAT),
            states=np.concatenate(self.states),
            inputs=np.concatenate(self.inputs),
            lengths=lengths,
            episode_ids=self.episode_ids,
            meta=np.array(json.dumps(self.meta)),
        )
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Dataset":
        """Read a data set written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as f:
            if "format" not in f or int(f["format"]) != _NPZ_FORMAT:
                raise ValueError(f"{path} is not a koopctl Dataset file (format {_NPZ_FORMAT})")
            lengths = f["lengths"]
            X, U = f["states"], f["inputs"]
            ids = f["episode_ids"]
            meta = json.loads(str(f["meta"]))
        S, Us = [], []
        xs = us = 0
        for T in lengths:
            S.append(X[xs: xs + T + 1])
            Us.append(U[us: us + T])
            xs += T + 1
            us += T
        return cls.from_trajectories(S, Us, ids, meta)

    def to_dataframe(self, state_names: Optional[Sequence[str]] = None,
                     input_names: Optional[Sequence[str]] = None):
        """One row per transition: episode, t, the state x_t, the input u_t and x_{t+1}.

        Columns are ``episode``, ``t``, the state names (``x0 ..`` by default), the input names
        (``u0 ..``) and the successor state names with a ``next_`` prefix.
        """
        import pandas as pd

        sn = list(state_names or self.meta.get("state_names") or [f"x{i}" for i in range(self.n_state)])
        un = list(input_names or self.meta.get("input_names") or [f"u{i}" for i in range(self.n_input)])
        if len(sn) != self.n_state or len(un) != self.n_input:
            raise ShapeError(f"expected {self.n_state} state names and {self.n_input} input names")
        frames = []
        for e, x, u in zip(self.episode_ids, self.states, self.inputs):
            T = u.shape[0]
            cols = {"episode": np.full(T, e), "t": np.arange(T)}
            cols.update({k: x[:-1, i] for i, k in enumerate(sn)})
            cols.update({k: u[:, i] for i, k in enumerate(un)})
            cols.update({f"next_{k}": x[1:, i] for i, k in enumerate(sn)})
            frames.append(pd.DataFrame(cols))
        return pd.concat(frames, ignore_index=True)
