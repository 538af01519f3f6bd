"""The evolution engine shared by the evolver islands and the behaviour service: pure
ask/tell algorithms (DE, JADE) with their state as values, and batched torch populations of
networks evaluated on an STM in one call."""
