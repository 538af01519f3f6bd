"""Controller islands: an island whose individuals are behaviours (ANN controllers) and
whose data are the behaviour service's current models (no bus here).

It is a model island in every other respect (persistent population, JADE or DE, migrants
with its siblings, LTM seeds, checkpoints); only the fitness differs: minus the mean
satisfaction imagined over rollouts inside the models of the newest
:class:`~mdb.messages.BehaviorContext` (:mod:`mdb.controllers`), from ``starts`` start
states drawn from the context's at each new context.
"""

from __future__ import annotations

import numpy as np

from mdb.config import Config, check_range
from mdb.controllers import ImaginedRollouts, ImaginedWorld
from mdb.evolution.algorithms import AlgorithmConfig
from mdb.messages import BehaviorContext
from services.evolver.island import Island, IslandConfig

class ControllerIslandConfig(IslandConfig):
    """A model island's configuration with a controller's defaults: a 2-4-1 tanh network
    per controller (inputs: what the satisfaction model reads), JADE on 20 of them, genes
    in [-3, 3]; recalled behaviours replace the worst without random immigrants (a fresh
    random controller is what the population already holds at the start)."""

    hidden: tuple[int, ...] = (4,)
    algorithm: AlgorithmConfig = AlgorithmConfig(name="jade", population=20, bound=3.0)
    random_immigrants: int = 0


class BehaviorIslandConfig(Config):
    """``[evolver.behaviors]``: what an evolver of a behaviour id (``b_<actuator>``) runs."""

    island: ControllerIslandConfig = ControllerIslandConfig()
    generations: int = 5          # per context (the behaviour sends one every `evolve_every` perceptions)
    starts: int = 32              # imagined start states per context, drawn from the context's

    def __post_init__(self) -> None:
        check_range("generations", self.generations, 1, 100_000)
        check_range("starts", self.starts, 1, 100_000)


class ControllerIsland(Island):
    def __init__(self, config: IslandConfig, n_inputs: int, starts: int = 32) -> None:
        layers = [n_inputs, *config.hidden, 1]
        super().__init__(config, n_inputs, 1, net=ImaginedRollouts(layers, config.activation,
                                                                   config.output_activation))
        self.n_starts = starts

    def set_context(self, context: BehaviorContext) -> None:
        """Evolve in this context's models from now on (its round is the island's version)."""
        if len(context.inputs) != self.layers[0]:
            raise ValueError(f"BehaviorContext: {len(context.inputs)} inputs, the island's controllers read "
                             f"{self.layers[0]}")
        starts = context.starts.array()
        pick = self.rng.choice(len(starts), min(self.n_starts, len(starts)), replace=False)
        self.net.set_world(ImaginedWorld.of(context), starts[np.sort(pick)], context.horizon)
        self._data_changed(context.round)
