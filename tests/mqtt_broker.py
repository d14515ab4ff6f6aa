"""A real mosquitto for tests and benchmarks: now in the testing kit (`uavsched_testing.brokers`).

Tests take a broker from the plugin's `mqtt_broker` fixture; this module stays for
`benchmarks/bench_daemon.py`, which runs one outside pytest.
"""

from uavsched_testing.brokers import MosquittoBroker, free_port

__all__ = ["MosquittoBroker", "free_port"]
