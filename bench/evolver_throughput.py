"""Evolver throughput: generations and evaluations per second of DE on an MLP's weights.

Side by side, on the same problem (fit an MLP to a fixed STM of a known function):
our engine (compiled kernels of one generation, float32; DE and JADE), scipy's
``differential_evolution(vectorized=True)`` with the population batched in numpy, and a
per-individual Python loop (the DEAP style).

    python bench/evolver_throughput.py [--quick] [--json PATH] [--device cuda]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import differential_evolution

from mdb.genome import n_weights, unpack
from mdb.evolution.algorithms import AlgorithmConfig, make
from mdb.evolution.population import BatchedMLP, configure_threads

SIZES = [  # (population, layers, samples)
    (40, [3, 8, 1], 100),
    (100, [3, 16, 1], 200),
    (1000, [3, 16, 1], 1000),
]
CUDA_SIZE = (10_000, [3, 16, 1], 1000)


def data(layers, samples, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (samples, layers[0])).astype(np.float32)
    y = (np.sin(2 * x[:, :1]) * 0.5 + 0.3 * x[:, 1:2] - 0.2 * x[:, 2:3] * x[:, :1]).astype(np.float32)
    return x, y


def ours(name, pop, layers, samples, generations, device="cpu"):
    x, y = data(layers, samples)
    net = BatchedMLP(layers, device=device)
    net.set_data(x, y)
    algo = make(AlgorithmConfig(name=name, population=pop))
    rng = np.random.default_rng(0)
    p0 = rng.uniform(-1, 1, (pop, n_weights(layers))).astype(np.float32)
    state = algo.init(p0, net.fitness(p0))
    for _ in range(5):  # warm-up
        t, state = algo.ask(state, rng)
        state = algo.tell(state, t, net.fitness(t))
    t0 = time.perf_counter()
    for _ in range(generations):
        t, state = algo.ask(state, rng)
        state = algo.tell(state, t, net.fitness(t))
    dt = time.perf_counter() - t0
    return generations / dt, float(state.fitness.min())


def numpy_population_mse(layers, x, y):
    def f(w):  # w: (D, P), scipy's vectorized convention
        pop = w.T.astype(np.float64)
        h = np.broadcast_to(x.astype(np.float64), (pop.shape[0], *x.shape))
        pos = 0
        for i, (a, b) in enumerate(zip(layers[:-1], layers[1:])):
            wm = pop[:, pos:pos + a * b].reshape(-1, a, b)
            pos += a * b
            bias = pop[:, None, pos:pos + b]
            pos += b
            h = h @ wm + bias
            if i < len(layers) - 2:
                h = np.tanh(h)
        return ((h - y) ** 2).mean(axis=(1, 2))
    return f


def scipy_de(pop, layers, samples, generations):
    x, y = data(layers, samples)
    d = n_weights(layers)
    f = numpy_population_mse(layers, x, y)
    init = np.random.default_rng(0).uniform(-1, 1, (pop, d))
    t0 = time.perf_counter()
    res = differential_evolution(f, [(-5, 5)] * d, maxiter=generations, init=init, vectorized=True,
                                 updating="deferred", polish=False, tol=0, atol=0, seed=0)
    dt = time.perf_counter() - t0
    return res.nit / dt, float(res.fun)


def per_individual_loop(pop, layers, samples, generations):
    x, y = data(layers, samples)
    d = n_weights(layers)
    rng = np.random.default_rng(0)
    population = rng.uniform(-1, 1, (pop, d))

    def mse(w):
        h = x
        for i, (wm, b) in enumerate(unpack(layers, w)):
            h = h @ wm + b
            if i < len(layers) - 2:
                h = np.tanh(h)
        return float(((h - y) ** 2).mean())

    fitness = np.array([mse(w) for w in population])
    t0 = time.perf_counter()
    for _ in range(generations):
        for i in range(pop):
            a, b, c = population[rng.choice(pop, 3, replace=False)]
            mutant = a + 0.5 * (b - c)
            cross = rng.random(d) < 0.9
            cross[rng.integers(d)] = True
            trial = np.where(cross, mutant, population[i])
            ft = mse(trial)
            if ft <= fitness[i]:
                population[i], fitness[i] = trial, ft
    dt = time.perf_counter() - t0
    return generations / dt, float(fitness.min())


def cuda_entry(device: str, gens: int) -> dict:
    """JADE on the GPU against the same on the CPU, at CUDA_SIZE (only with --device cuda)."""
    if device != "cuda":
        return {"status": "not asked (--device cuda)"}
    if not torch.cuda.is_available():
        return {"status": "no GPU available: torch.cuda.is_available() is False"}
    pop, layers, samples = CUDA_SIZE
    n = max(5, gens // 20)
    gpu_rate, _ = ours("jade", pop, layers, samples, n, device="cuda")
    cpu_rate, _ = ours("jade", pop, layers, samples, max(3, n // 10))
    return {"status": "measured", "device_name": torch.cuda.get_device_name(0), "population": pop,
            "layers": layers, "samples": samples, "cuda_gens_per_s": gpu_rate, "cpu_gens_per_s": cpu_rate,
            "cuda_us_per_gen": 1e6 / gpu_rate, "cpu_us_per_gen": 1e6 / cpu_rate, "speedup_vs_cpu": gpu_rate / cpu_rate}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                    help="cuda: also time JADE at pop 10,000 on the GPU against the same on the CPU")
    ns = ap.parse_args(argv)
    configure_threads(1)
    gens = 200 if ns.quick else 1000
    repeats = 2 if ns.quick else 3
    rows, result = [], {"threads": torch.get_num_threads(), "repeats_best_of": repeats, "sizes": []}

    def generations_for(pop, samples):
        # The largest size costs ~10 ms a generation: fewer of them keep --quick within a minute.
        return max(10, gens * 4000 // (pop * samples)) if pop * samples > 40_000 else gens

    def best_of(fn, *args):
        # Engines run interleaved and each keeps its best run: a shared machine's noise
        # then hits every engine alike instead of skewing one ratio.
        return max((fn(*args) for _ in range(repeats)), key=lambda r: r[0])

    for pop, layers, samples in SIZES:
        label = f"pop {pop}, {'-'.join(map(str, layers))} MLP ({n_weights(layers)} weights), {samples} samples"
        n = generations_for(pop, samples)
        de_rate, de_best = best_of(ours, "de", pop, layers, samples, n)
        jade_rate, jade_best = best_of(ours, "jade", pop, layers, samples, n)
        sp_rate, sp_best = best_of(scipy_de, pop, layers, samples, n)
        loop_rate, loop_best = per_individual_loop(pop, layers, samples, max(2, n // 20))
        entry = {
            "population": pop, "layers": layers, "samples": samples, "generations": n,
            "ours_de_us_per_gen": 1e6 / de_rate, "ours_jade_us_per_gen": 1e6 / jade_rate,
            "scipy_de_us_per_gen": 1e6 / sp_rate,
            "ours_de_gens_per_s": de_rate, "ours_de_evals_per_s": de_rate * pop,
            "ours_jade_gens_per_s": jade_rate, "ours_jade_evals_per_s": jade_rate * pop,
            "scipy_de_gens_per_s": sp_rate, "scipy_de_evals_per_s": sp_rate * pop,
            "loop_de_gens_per_s": loop_rate, "loop_de_evals_per_s": loop_rate * pop,
            "speedup_vs_scipy": de_rate / sp_rate, "jade_speedup_vs_scipy": jade_rate / sp_rate,
            "speedup_vs_loop": de_rate / loop_rate,
            "best_mse": {"ours_de": de_best, "ours_jade": jade_best, "scipy_de": sp_best},
        }
        result["sizes"].append(entry)
        rows.append((label, entry))
    result["cuda"] = cuda_entry(ns.device, gens)
    print(f"\nDE on MLP weights, one CPU thread, {gens} generations (fewer at the largest size)")
    print(f"{'problem':<52} {'engine':<22} {'gens/s':>9} {'us/gen':>9} {'evals/s':>10} {'x scipy':>8}")
    for label, e in rows:
        for engine, key in [("ours, DE/rand/1/bin", "ours_de"), ("ours, JADE", "ours_jade"),
                            ("scipy DE vectorized", "scipy_de"), ("per-individual loop", "loop_de")]:
            rate = e[f"{key}_gens_per_s"]
            print(f"{label:<52} {engine:<22} {rate:>9.0f} {1e6 / rate:>9.1f} {rate * e['population']:>10.0f} "
                  f"{rate / e['scipy_de_gens_per_s']:>8.2f}")
            label = ""
    cuda = result["cuda"]
    if "speedup_vs_cpu" in cuda:
        print(f"\nJADE at pop {cuda['population']}, 3-16-1, {cuda['samples']} samples: "
              f"cuda {cuda['cuda_gens_per_s']:.1f} gens/s, cpu {cuda['cpu_gens_per_s']:.2f} gens/s, "
              f"{cuda['speedup_vs_cpu']:.1f}x")
    elif ns.device == "cuda":
        print(f"\n--device cuda: {cuda['status']}")
    if ns.json:
        Path(ns.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
