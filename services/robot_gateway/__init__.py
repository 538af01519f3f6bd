"""The robot gateway: TCP server for robots, perception package, reactive executor."""
