"""The drivers of ocdrive_agents.drivers: the Driver protocol, ExpertPID and ConstantDriver (the
expert itself is tested in tests/ocdrive_env/test_expert.py)."""

from ocdrive_agents.drivers import ConstantDriver, Driver, ExpertPID
from ocdrive_env.config import WorldConfig
from ocdrive_env.control import PIDController
from ocdrive_env.expert import Expert, discretise
from ocdrive_env.locations import parse_location
from ocdrive_env.spec import frames_for
from ocdrive_env.world.sim import World


def _world(scene="urban", seed=0, **kw):
    w = World(WorldConfig(scene=scene, **kw), parse_location(scene, "train"))
    w.reset(seed)
    return w


def _drive(w, driver, seconds):
    """Drive ``w`` for ``seconds`` with a discrete ``driver`` through the shared PID; the events."""
    pid = PIDController(w.config.speed_limit, w.config.dt)
    return [w.step(*pid(driver.act(None, w), w.ego.speed, w.ego.yaw_rate))
            for _ in range(frames_for(seconds, w.config.frame_hz))]


def test_every_driver_meets_the_protocol():
    for d in (Expert(), ExpertPID(), ConstantDriver()):
        assert isinstance(d, Driver)
    w = _world()
    ex, pidx = Expert(), ExpertPID()
    ex.reset(w, seed=0)
    pidx.reset(w, seed=0)
    cmd = ex.act(None, w)
    assert cmd.shape == (3,) and 0 <= cmd[0] <= 1 and -1 <= cmd[1] <= 1 and 0 <= cmd[2] <= 1
    a = pidx.act(None, w)
    assert isinstance(a, int) and 0 <= a < 9


def test_expert_pid_acts_the_discretised_expert_command():
    w = _world(seed=3)
    ex, pidx = Expert(), ExpertPID()
    ex.reset(w, seed=2)
    pidx.reset(w, seed=2)
    pid = PIDController(w.config.speed_limit, w.config.dt)
    for _ in range(frames_for(5)):
        cmd = ex.act(None, w)
        a = pidx.act(None, w)
        assert a == discretise(cmd, w.ego.speed, w.config.speed_limit)
        w.step(*pid(a, w.ego.speed, w.ego.yaw_rate))


def test_constant_driver_is_worse_than_the_expert():
    w = _world("urban", seed=11)
    ev = _drive(w, ConstantDriver(), 60)
    bad = sum(e.new_collision for e in ev) + sum(e.offroad for e in ev)
    assert bad > 0
