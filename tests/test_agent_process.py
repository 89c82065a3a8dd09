"""An agent process on its own: boots, follows perceptions, safe-stops without them and resumes.

The test plays the plant: a Zenoh router that serves the scenario, publishes perceptions
and listens on the CAN bus (the Zenoh transport) for the agent's wheel-force frames.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time


from formation.bus import checks, schemas
from formation.bus.can_bus import open_can_bus
from formation.bus.can_frames import WheelCommand, decode_frame
from formation.bus.keys import Keys
from formation.bus.session import build_config, client_options, open_session, router_options
from formation.bus.wire import perception_messages
from formation.plant.world import World

from conftest import make_scenario, stop_and_read


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_every_session_has_scouting_and_gossip_off_and_explicit_endpoints(tmp_path) -> None:
    unsafe = tmp_path / "zenoh.json5"
    unsafe.write_text('{scouting: {multicast: {enabled: true}, gossip: {enabled: true}}, '
                      'listen: {endpoints: ["tcp/[::]:0"]}}')
    for opts in (router_options("tcp/127.0.0.1:7999", unsafe), client_options("tcp/127.0.0.1:7999", unsafe)):
        conf = build_config(opts)
        scouting = json.loads(conf.get_json("scouting"))
        assert scouting["multicast"]["enabled"] is False and scouting["gossip"]["enabled"] is False
        assert json.loads(conf.get_json("listen/endpoints")) == list(opts.listen)
        assert json.loads(conf.get_json("connect/endpoints")) == list(opts.connect)
        assert all("127.0.0.1" in e for e in [*opts.listen, *opts.connect])


def test_without_an_endpoint_option_the_config_files_endpoints_are_used(tmp_path) -> None:
    from formation.bus.session import DEFAULT_ENDPOINT

    conf = tmp_path / "agent.json5"
    conf.write_text('{connect: {endpoints: ["tls/10.0.0.1:7447"]}, listen: {endpoints: {router: ["tls/0.0.0.0:7447"]}}}')
    assert client_options(None, conf).connect == ("tls/10.0.0.1:7447",)
    assert router_options(None, conf).listen == ("tls/0.0.0.0:7447",)
    assert client_options("tcp/127.0.0.1:9", conf).connect == ("tcp/127.0.0.1:9",), "an explicit endpoint wins"
    bare = tmp_path / "bare.json5"
    bare.write_text("{}")
    assert client_options(None, bare).connect == (DEFAULT_ENDPOINT,) == client_options().connect
    assert router_options(None, bare).listen == (DEFAULT_ENDPOINT,)


class FakePlant:
    """Just enough of a plant for one agent: scenario, perceptions, and its CAN frames."""

    def __init__(self, run: str, endpoint: str) -> None:
        self.sc = make_scenario("formation")
        self.keys = Keys(run)
        self.session = open_session(router_options(endpoint))
        data = json.dumps(self.sc.to_dict()).encode()
        self.queryable = self.session.declare_queryable(self.keys.scenario, lambda q: q.reply(self.keys.scenario, data))
        self.status: list[schemas.AgentStatus] = []
        self.status_sub = self.session.declare_subscriber(
            self.keys.agent_status(3), lambda s: self.status.append(schemas.decode(s.payload.to_bytes(),
                                                                                   schemas.AgentStatus)))
        self.bus, _ = open_can_bus("zenoh:can0", run=run, session=self.session)
        self.token = self.session.liveliness().declare_token(self.keys.alive("plant", "plant"))
        self.world = World(self.sc)
        self.step = 0

    def publish(self) -> schemas.Perception:
        msg = perception_messages(self.step, self.world.time, self.world.sense())[2]  # robot 3
        self.session.put(self.keys.perception(3), schemas.encode(msg))
        self.step += 1
        return msg

    def wait_for_agent(self, timeout: float = 30.0) -> None:
        """Until the agent's liveliness token is there, as the plant waits before its first step."""
        deadline = time.monotonic() + timeout
        while not list(self.session.liveliness().get(self.keys.alive("agent", 3), timeout=1.0)):
            assert time.monotonic() < deadline, "the agent never came (back)"
            time.sleep(0.1)

    def commands(self, seconds: float) -> list[WheelCommand]:
        out, end = [], time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            frame = self.bus.recv(timeout=left)
            if frame is not None:
                cmd = decode_frame(frame)
                assert isinstance(cmd, WheelCommand) and cmd.node == 3
                out.append(cmd)
        return out

    def states(self) -> list[str]:
        return [s.state for s in self.status]

    def close(self) -> None:
        self.bus.shutdown()
        for h in (self.token, self.queryable, self.status_sub):
            h.undeclare()
        self.session.close()


def test_agent_follows_safe_stops_and_resumes() -> None:
    run, endpoint = "agent-test", f"tcp/127.0.0.1:{_port()}"
    plant = FakePlant(run, endpoint)
    agent = subprocess.Popen([sys.executable, "-m", "formation.tools.cli", "agent", "--id", "3", "--run", run,
                              "--connect", endpoint, "--can", "zenoh:can0", "--perception-timeout", "0.3"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        while "waiting" not in plant.states():
            assert time.monotonic() < deadline and agent.poll() is None, "agent did not boot"
            time.sleep(0.05)
        cmds: list[WheelCommand] = []
        for _ in range(20):  # it answers each perception with one enabled command for that step
            # The next perception only once this one is answered: an agent busy past the next (its first step,
            # a loaded machine) takes the newest of those waiting, and then skips a step (seen: 1, 2, 3, ... on a
            # busy clean-clone run).
            step, deadline = plant.publish().step, time.monotonic() + 5
            while not any(c.enable and c.step == step for c in cmds) and time.monotonic() < deadline:
                cmds += plant.commands(0.05)
        answered = [c for c in cmds if c.enable]
        assert [c.step for c in answered] == list(range(len(answered))) and len(answered) >= 18
        assert any(abs(c.f1) > 0 for c in answered)
        assert [(b.alive - a.alive) % 16 for a, b in zip(cmds, cmds[1:])] == [1] * (len(cmds) - 1)
        silent = plant.commands(1.0)  # no perception: safe stop, zero force, Enable=0
        assert silent and all(not c.enable and c.f1 == 0 and c.f2 == 0 for c in silent)
        states = plant.states()
        assert "safe_stop" in states
        plant.publish()
        resumed = plant.commands(0.2)
        assert any(c.enable for c in resumed) and "running" in plant.states()[len(states):]
        # The last step: no perception is due after it, so no safe stop. A jump that far is plausible
        # only after a while (bus.checks.plausible_ahead): wait for it.
        jump = plant.sc.steps - plant.step
        wait = next(w / 10 for w in range(1000) if checks.plausible_ahead(w / 10, plant.sc.dt) >= jump)
        plant.commands(wait + 0.2)  # its safe-stop frames
        before = [c.step for c in resumed if c.enable][-1]
        plant.step = plant.sc.steps
        plant.publish()
        last = plant.commands(1.0)
        # A safe-stop frame may still be on its way as the perception goes out (it says the step before);
        # after the answer to the last step nothing follows.
        answer = next(i for i, c in enumerate(last) if c.enable)
        assert all((c.step, c.enable, c.f1, c.f2) == (before, False, 0, 0) for c in last[:answer]), last
        assert [(c.step, c.enable) for c in last[answer:]] == [(plant.sc.steps, True)]
        assert plant.states()[-1] == "running"
        out = stop_and_read(agent)
        assert agent.returncode == 0, out
        assert "safe_stop -> running" in out and "-> stopped" in out
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
        plant.close()


def test_a_waiting_agent_starts_afresh_with_a_restarted_plant() -> None:
    """The plant dies and a new one comes up on the same endpoint from step 0: the agent, left
    waiting in safe stop, answers the new step 0 with a fresh controller (not "old step")."""
    from formation.agent.program import RobotProgram
    from formation.bus.can_frames import quantize_force

    run, endpoint = "agent-restart", f"tcp/127.0.0.1:{_port()}"
    plant = FakePlant(run, endpoint)
    agent = subprocess.Popen([sys.executable, "-m", "formation.tools.cli", "agent", "--id", "3", "--run", run,
                              "--connect", endpoint, "--can", "zenoh:can0", "--perception-timeout", "0.3",
                              "--on-plant-loss", "wait"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        plant.wait_for_agent(60.0)
        answered = []
        for _ in range(30):
            plant.publish()
            answered += [c for c in plant.commands(0.05) if c.enable]
        assert answered and answered[-1].step >= 20
        plant.close()
        time.sleep(1.0)  # the agent is in safe stop, waiting for a plant
        plant = FakePlant(run, endpoint)
        plant.wait_for_agent()
        first = plant.publish()
        got: list[WheelCommand] = []
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:  # the agent's declarations reach a new router in any order
            plant.session.put(plant.keys.perception(3), schemas.encode(first))
            got = [c for c in plant.commands(0.2) if c.enable]
        assert {c.step for c in got} == {0}, "the new plant's step 0 is answered"
        fresh = RobotProgram(plant.sc, 3).step(first)
        # Asked again (the loop's puts may arrive twice), it answers the same.
        assert {(c.f1, c.f2) for c in got} == {(float(quantize_force(fresh.f1)), float(quantize_force(fresh.f2)))}, \
            "with a fresh controller memory"
        out = stop_and_read(agent)
        assert agent.returncode == 0, out
        assert "plant's liveliness token is gone" in out and "a new run of it" in out, out
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
        plant.close()
