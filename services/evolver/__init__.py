"""The evolver: persistent populations of neural models, one island per process."""
