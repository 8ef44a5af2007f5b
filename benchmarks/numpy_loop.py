"""The honest reference: the same learning as the batched learner, one episode at a time in plain
NumPy (no torch), as a worker the benchmarks start in a fresh subprocess.

    python benchmarks/numpy_loop.py --episodes 1024 [--gamma 0.5] [--iterations FILE] [--stride S]

Per episode, per iteration, exactly what ``MultistepQLearner`` does on configs/ro_sweep.yaml
(window_start, restarts, segments of l rows, the paper's probing at 0.001 of the reference,
beta 4, 30 rows): the behaviour pieces and branch rollouts (all rows of an episode at once, as
NumPy vectors), the quadratic features, the equilibrated least squares with the exosystem's
invariant appended as a constraint row, its rank check (singular values) and the greedy gain.
Each episode runs the number of iterations the batched run gave it (``--iterations``: a JSON
list; without it, the stopping rule max|dH| <= tol max|H| with tol 1e-10). The exact linear
relations of the rows are not searched for (the inverter's rows have none). Prints one JSON line
with the process's CPU and wall time (imports included) and every episode's K, so the benchmark
can check it learned what the batched learner learned (``--stride S``: only episodes 0, S, 2S,
... of the sweep, for a per-episode time on a shorter run).
"""

from __future__ import annotations

import time

_WALL0 = time.perf_counter()
_CPU0 = time.process_time()

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402

import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402

Lf, Cf, r_, T = 3.56e-3, 9.92e-6, 0.4, 1e-4
Q, R, N, SAMPLES, BETA, SCALE = 0.1, 0.001, 2, 30, 4.0, 0.001


def inverter(Ro: float):
    Ac = np.array([[-1.0 / (Ro * Cf), 1.0 / Cf], [-1.0 / Lf, -r_ / Lf]])
    Bc = np.array([[0.0], [1.0 / Lf]])
    block = np.zeros((3, 3))
    block[:2, :2], block[:2, 2:] = Ac, Bc
    E = scipy.linalg.expm(block * T)
    return E[:2, :2], E[:2, 2:], np.array([[1.0, 0.0]])


def exo():
    a = 2 * math.pi * 50.0 * T
    F = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    return F, np.array([0.0, 1.0]), np.array([[1.0, 0.0]])


def probing(k: int) -> float:
    return SCALE * (7 * math.sin(k) + 5 * math.cos(2 * k) + 9 * math.sin(8 * k) + 2 * math.cos(6 * k))


class Episode:
    """One episode: x (rows, n), w (rows, q), window ub (rows, N), yb (rows, N), wb (rows, N, q)."""

    def __init__(self, Ro: float, gamma: float):
        self.A, self.B, self.C = inverter(Ro)
        self.F, self.w0, self.Cr = exo()
        self.gamma = gamma
        self.l = N * 2 + 2 + 1
        self.K = np.zeros(self.l - 1)
        self.H = np.zeros((self.l, self.l))
        self.iu = np.triu_indices(self.l)
        self.inv = self.exo_invariant()

    def exo_invariant(self) -> np.ndarray:
        """The quadratic invariants of w (as :func:`exosystem_invariants`): theta directions."""
        q, f = 2, self.l * (self.l + 1) // 2
        iq = np.triu_indices(q)
        w, cols = self.w0, []
        for _ in range(q * (q + 1) // 2 + 1):
            wq = w[iq[0]] * w[iq[1]]
            cols.append(wq / max(np.linalg.norm(wq), 1e-300))
            w = self.F @ w
        U, s, _ = np.linalg.svd(np.stack(cols, -1))
        d = q * (q + 1) // 2
        size = np.concatenate([s, np.zeros(max(0, d - len(s)))])[:d]
        forms = U[:, size <= np.finfo(float).eps * (d + 1) * s[0] * 10]
        out = []
        off = 2 * N
        pos = {(i, k): c for c, (i, k) in enumerate(zip(*self.iu))}
        for c in range(forms.shape[1]):
            e = np.zeros(f)
            for j, (a, b) in enumerate(zip(*iq)):
                e[pos[(off + a, off + b)]] = forms[j, c]
            out.append(e / np.linalg.norm(e))
        return np.stack(out, -1) if out else np.zeros((f, 0))

    def fresh(self, rows: int = 1, w=None):
        return [np.zeros((rows, 2)), np.tile(self.w0, (rows, 1)) if w is None else w.copy(),
                np.zeros((rows, N)), np.zeros((rows, N)), np.zeros((rows, N, 2))]

    @staticmethod
    def zp(s):
        return np.concatenate([s[2], s[3], s[4][:, -1]], -1)

    def step(self, s, u):
        x, w, ub, yb, wb = s
        y = x @ self.C.T                                     # (rows, 1)
        e = y - w @ self.Cr.T
        U = Q * (e ** 2).sum(-1) + R * (u ** 2).sum(-1)
        ub = np.concatenate([u, ub[:, :-1]], 1)
        yb = np.concatenate([y, yb[:, :-1]], 1)
        wb = np.concatenate([w[:, None], wb[:, :-1]], 1)
        return [x @ self.A.T + u @ self.B.T, w @ self.F.T, ub, yb, wb], U

    def warm_up(self, s, k: int, steps: int):
        for _ in range(steps):
            s, _ = self.step(s, np.full((1, 1), probing(k)))
            k += 1
        return s, k

    def behaviour(self, s, k: int, steps: int):
        zps, us, Us, after = [], [], [], []
        for _ in range(steps):
            zp = self.zp(s)
            u = -zp @ self.K[None].T + probing(k)
            s, U = self.step(s, u)
            zps.append(zp[0]), us.append(u[0]), Us.append(U[0]), after.append(s)
            k += 1
        return zps, us, Us, after, s, k

    def collect(self, s, k: int, N_j: int):
        count = -(-SAMPLES // self.l)
        lengths = [SAMPLES // count + (i < SAMPLES % count) for i in range(count)]
        zps, us, Us, after = [], [], [], []
        for i, length in enumerate(lengths):
            if i > 0:
                s, k = self.warm_up(self.fresh(w=s[1]), k, N + 1)
            a, b, c, d, s, k = self.behaviour(s, k, length)
            zps += a
            us += b
            Us += c
            after += d
        branch = [np.concatenate([st[i] for st in after], 0) for i in range(5)]
        cost = np.array(Us)
        for i in range(1, N_j):
            branch, U = self.step(branch, -self.zp(branch) @ self.K[None].T)
            cost = cost + self.gamma ** i * U
        z = np.concatenate([np.array(zps), np.array(us)], -1)
        return z, cost, self.zp(branch), s, k

    def solve(self, z, cost, zp_end, N_j: int):
        f = self.l * (self.l + 1) // 2
        z_end = np.concatenate([zp_end, -zp_end @ self.K[None].T], -1)
        Y = cost + self.gamma ** N_j * np.einsum("ri,ij,rj->r", z_end, self.H, z_end)
        Phi = z[:, self.iu[0]] * z[:, self.iu[1]]
        col = np.abs(Phi).max(0)
        col = np.where(col > 0, col, 1.0)
        ys = max(np.abs(Y).max(), 1e-300)
        Cs = self.inv / col[:, None]
        Cs = Cs / np.maximum(np.linalg.norm(Cs, axis=0), 1e-300)
        A = np.concatenate([Phi / col, Cs.T], 0)
        b = np.concatenate([Y / ys, np.zeros(Cs.shape[1])])
        s = np.linalg.svd(A, compute_uv=False)
        rank = int((s > np.finfo(float).eps * max(A.shape) * s[0]).sum())
        if rank < f:
            raise RuntimeError(f"rank {rank} < {f}: the sweep's rows should determine H")
        theta = np.linalg.lstsq(A, b, rcond=None)[0] * ys / col
        upper = np.zeros((self.l, self.l))
        upper[self.iu] = theta
        H = 0.5 * (upper + upper.T)
        K = np.linalg.solve(H[-1:, -1:], H[-1:, :-1])[0]
        return H, K


def learn(ep: Episode, iterations: int | None, tol: float = 1e-10):
    s, k = ep.warm_up(ep.fresh(), 0, N)
    j = 0
    while j < (iterations if iterations is not None else 50):
        N_j = 1 + int(math.floor(BETA * math.sqrt(j) + 1e-12))
        if j > 0:
            s, k = ep.warm_up(ep.fresh(), k, N)
        z, cost, zp_end, s, k = ep.collect(s, k, N_j)
        H, K = ep.solve(z, cost, zp_end, N_j)
        dH = np.abs(H - ep.H).max()
        ep.H, ep.K = H, K
        j += 1
        if iterations is None and dH <= tol * np.abs(H).max():
            break
    return ep.K


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, required=True)
    ap.add_argument("--gamma", type=float, default=0.5)
    ap.add_argument("--iterations", default=None, help="JSON file: a list of iterations per episode")
    ap.add_argument("--stride", type=int, default=1, help="only every stride-th episode of the sweep")
    args = ap.parse_args()
    B = args.episodes
    Ro = np.linspace(40.0, 60.0, B) if B > 1 else np.array([50.0])
    its = json.load(open(args.iterations)) if args.iterations else [None] * B
    Ks = [learn(Episode(float(Ro[b]), args.gamma), its[b]).tolist() for b in range(0, B, args.stride)]
    print(json.dumps({"episodes": B, "cpu_s": time.process_time() - _CPU0,
                      "wall_s": time.perf_counter() - _WALL0, "K": Ks}))


if __name__ == "__main__":
    main()
