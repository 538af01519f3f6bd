"""The bus contract: the README's table is the services' own declarations, and each
service declares on the bus exactly what it says (checked on the in-process bus, which
records every declaration, over a lockstep run of the full experiment)."""

from __future__ import annotations

import re

import pytest
import zenoh

from mdb.contract import RUNTIME_PORTS, markdown, shipped_specs
from mdb.lab import InProcessRun
from mdb.service import load_spec
from tests.helpers.bus import REPO


def test_the_readme_table_is_generated_from_the_declarations():
    text = (REPO / "README.md").read_text()
    block = re.search(r"<!-- contract:begin[^>]*-->\n(.*?)\n<!-- contract:end -->", text, re.S)
    assert block, "README.md: the contract block is missing"
    assert block.group(1).strip() == markdown(shipped_specs()), "README.md's bus contract table is stale: " \
                                                                "paste the output of `mdb contract`"


@pytest.fixture(scope="module")
def full_run():
    with InProcessRun(REPO / "deploy/full.toml", seed=0) as run:
        run.run(40)   # long enough for every query (snapshots, LTM seeds) to have been asked
        yield run


def _matches(key: str, selector: str) -> bool:
    return zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(selector))


@pytest.mark.parametrize("service", ["robot_gateway", "memory", "evolver", "dms", "behavior"])
def test_each_service_declares_on_the_bus_exactly_its_ports(full_run, service):
    spec = load_spec(service)
    declared = [(p.kind, p.selector) for p in (*spec.ports, *RUNTIME_PORTS)]
    instances = [rt for rt in full_run.runtimes.values() if rt.service == service]
    assert instances
    for rt in instances:
        actual = set(rt._transport.declared)
        undeclared = [(k, key) for k, key in actual if not any(k == dk and _matches(key, sel) for dk, sel in declared)]
        assert not undeclared, f"{service} uses ports it does not declare: {undeclared}"
        optional = {p.selector for p in spec.ports if p.kind == "asks" and p.key.__name__ == "ltm"}
        conditional = {(p.kind, p.selector) for p in spec.ports if p.when}   # full.toml selects directly
        unused = [(dk, sel) for dk, sel in declared
                  if sel not in optional and (dk, sel) not in conditional
                  and not any(k == dk and _matches(key, sel) for k, key in actual)]
        if service == "behavior":   # its behaviour network is published once one has evolved
            unused = [u for u in unused if "behavior/current" not in u[1]]
        assert not unused, f"{service} declares ports it never uses: {unused}"
