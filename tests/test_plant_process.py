"""The plant on its own, the test playing an agent and a recorder on its Zenoh router.

After the run the agents answer the plant's ``finished`` with Enable=0 frames. They and the
recorder reach each other through the plant's router, so the plant must stay up until
those frames are in (CI once recorded a run without one robot's stop frame).
"""

from __future__ import annotations

import queue
import threading
import time

import pytest

from formation.agent.program import wheel_frame
from formation.bus import schemas
from formation.bus.can_bus import open_can_bus
from formation.bus.can_frames import WheelCommand, decode_frame
from formation.bus.keys import Keys
from formation.bus.session import client_options, open_session, router_options
from formation.plant.runtime import Plant, PlantOptions
from formation.tools.launch.launcher import free_port

from conftest import make_scenario

LATE = 0.5  # s the test agent waits after "finished" before its Enable=0 frame


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_the_plant_stays_up_for_the_agents_enable_0_frames(mode: str) -> None:
    run = f"settle-{mode}"
    keys = Keys(run)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sc = make_scenario("formation", duration=0.05)
    plant = Plant(PlantOptions(scenario=sc, run=run, zenoh=router_options(endpoint), mode=mode, can="zenoh:can0",
                               boot_timeout=1.0))  # only robot 1 comes: the plant goes on without the others
    ended: list[float] = []
    thread = threading.Thread(target=lambda: (plant.run(), ended.append(time.monotonic())), daemon=True)
    thread.start()
    agent = recorder = None
    try:
        agent = open_session(client_options(endpoint, timeout=10.0))
        recorder = open_session(client_options(endpoint, timeout=10.0))
        seen, _ = open_can_bus("zenoh:can0", run=run, session=recorder)
        bus, _ = open_can_bus("zenoh:can0", run=run, session=agent, receive=False)
        inbox: queue.Queue[int] = queue.Queue()
        finished = threading.Event()

        def on_status(sample) -> None:
            if schemas.decode(sample.payload.to_bytes(), schemas.PlantStatus).state == "finished":
                finished.set()

        subs = [agent.declare_subscriber(keys.perception(1), lambda s: inbox.put(
                    schemas.decode(s.payload.to_bytes(), schemas.Perception).step)),
                agent.declare_subscriber(keys.plant_status, on_status)]
        token = agent.liveliness().declare_token(keys.alive("agent", 1))
        alive = step = 0
        while not finished.is_set():
            try:
                step = inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            alive = (alive + 1) % 16
            bus.send(wheel_frame(1, 0.1, 0.1, step, alive, enable=True))
        time.sleep(LATE)
        sent = time.monotonic()
        bus.send(wheel_frame(1, 0.0, 0.0, step, (alive + 1) % 16, enable=False))
        thread.join(timeout=10.0)
        assert not thread.is_alive() and ended and ended[0] >= sent, "the plant closed before the Enable=0 frame"
        stops = []
        while (frame := seen.recv(timeout=0.5)) is not None:
            cmd = decode_frame(frame)
            if isinstance(cmd, WheelCommand) and not cmd.enable:
                stops.append(cmd)
        assert [(c.node, c.step) for c in stops] == [(1, step)], "the recorder's side got the stop frame"
        assert plant.drivers.enable.tolist() == [False] * sc.n
        token.undeclare()
        for s in subs:
            s.undeclare()
        bus.shutdown()
        seen.shutdown()
    finally:
        plant.opts.stop.set()
        thread.join(timeout=10.0)
        for s in (agent, recorder):
            if s is not None:
                s.close()
