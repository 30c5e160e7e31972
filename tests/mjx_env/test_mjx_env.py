"""mjx_env: physics agreement, behaviour under faults, traces, bad input.

One batch shape (8 robots x 160 observation steps) is used throughout, so the
fleet rollout compiles once per process (and is cached across runs).
"""

import numpy as np
import pytest

jax = pytest.importorskip("jax")
mujoco = pytest.importorskip("mujoco")

from hhmm_jax.spec import paper_spec
from hhmm_jax.traces import load_traces
from mjx_env import env, faults as F, fleet, plans as P, world

CFG = env.SimConfig(n_steps=160)
B = 8
SPEC = paper_spec()
MOVE_TO_OBJ, MOVE_TO_LOC, PICK_UP, PUT_DOWN = 0, 1, 2, 3


def _scenario_batch():
    ps = [P.scenario_plan(n) for n in ["I", "II", "II-ball", "III"]] + [P.scenario_plan("I")] * 4
    f = F.no_faults(B)
    for i, n in enumerate(["I", "II", "II-ball", "III"]):
        f = F.scenario_faults(n, f, i)
    f = F.set_fault(f, 5, loc_onset=5, loc_mode=1, loc_jump=np.array([0.3, 0.2, 0.1], np.float32))
    f = F.set_fault(f, 6, grip_onset=0, grip_mode=1, grip_force=0.2)
    f = F.set_fault(f, 7, grip_onset=0, grip_mode=2)
    return ps, f          # robot 4 is healthy


@pytest.fixture(scope="module")
def scen():
    ps, f = _scenario_batch()
    return fleet.simulate(jax.random.key(0), ps, f, CFG)


def _actions(tr, b):
    bt = tr.batch
    n = int(np.asarray(bt.action_mask[b]).sum())
    return [(int(bt.action_type[b, k]), int(bt.action_status[b, k])) for k in range(n)]


@pytest.mark.mjx
@pytest.mark.timeout(300)
def test_healthy_pick_and_place(scen):
    assert _actions(scen, 4) == [(MOVE_TO_OBJ, 0), (PICK_UP, 0), (MOVE_TO_LOC, 0), (PUT_DOWN, 0)]
    # the beach ball ends in zone Z1, on the floor
    last = int(np.asarray(scen.batch.action_end[4, 3])) - 1
    xyz = scen.extras["obj_xyz"][4, last, world.OBJECT_CLASSES.index("beach_ball")]
    assert np.linalg.norm(xyz[:2] - world.ZONES_XY[0]) < 0.3 and xyz[2] < 0.15
    u = np.asarray(scen.labels.u_action[4])
    assert np.all(u[np.asarray(scen.batch.related[4])] == 0)


@pytest.mark.mjx
@pytest.mark.timeout(300)
def test_scenario_I_vision_fault_retried(scen):
    assert _actions(scen, 0) == [(MOVE_TO_OBJ, 0), (PICK_UP, 1), (PICK_UP, 1), (PICK_UP, 1)]
    from hhmm_jax.spec import instantiate_models
    models = [m.name for m in instantiate_models(SPEC, ["pin", "beach_ball"], ["A", "B"])]
    vb = models.index("vision(B)")
    act = np.asarray(scen.batch.active[0, :, vb])
    sym = np.asarray(scen.batch.symbols[0, :, vb])
    assert np.mean(sym[act & (sym[:, 0] >= 0), 0] == 2) > 0.5            # low similarity
    assert np.mean(sym[act & (sym[:, 1] >= 0), 1] == 1) > 0.5            # size conflict
    assert np.all(np.asarray(scen.labels.u_action[0, :4, vb]) == 1)
    assert np.asarray(scen.labels.z[0, :, vb])[act].mean() > 0.5


@pytest.mark.mjx
@pytest.mark.timeout(300)
def test_gripper_faults_fail_pickup_with_pressure_symptom(scen):
    g = 3   # models of two-object plans: vision(A), vision(B), localization, gripper, external
    for b in (1, 2, 6, 7):
        acts = _actions(scen, b)
        assert acts[0] == (MOVE_TO_OBJ, 0) and acts[1:] == [(PICK_UP, 1)] * 3, (b, acts)
        sym = np.asarray(scen.batch.symbols[b, :, g, 0])
        on = np.asarray(scen.batch.active[b, :, g]) & (np.asarray(scen.batch.step_action[b]) >= 1)
        assert np.mean(sym[on] >= 1) > 0.2, (b, sym[on])
        assert np.asarray(scen.labels.u_action[b, 1, g]) == 1
    # the healthy robot's gripper reads "expected" while carrying
    sym = np.asarray(scen.batch.symbols[4, :, g, 0])
    on = np.asarray(scen.batch.active[4, :, g])
    assert np.mean(sym[on] == 0) > 0.8


@pytest.mark.mjx
@pytest.mark.timeout(300)
def test_localization_and_external_faults(scen):
    # localization jump: move_to_obj fails, pose_offset large
    assert _actions(scen, 5) == [(MOVE_TO_OBJ, 1)]
    loc = 2
    sym = np.asarray(scen.batch.symbols[5, :, loc, 0])
    m = np.asarray(scen.batch.step_mask[5])
    assert np.all(sym[5:][m[5:]] >= 1)
    # scenario III: the pin is removed during the approach -> move_to_obj fails, scene inconsistent
    assert _actions(scen, 3) == [(MOVE_TO_OBJ, 1)]
    pin = world.OBJECT_CLASSES.index("pin")
    xyz = scen.extras["obj_xyz"][3, :, pin]
    assert np.linalg.norm(xyz[5, :2] - [1.8, 0.2]) < 0.05 and xyz[20, 0] > 20    # removed at step 12
    ext = 4
    sym = np.asarray(scen.batch.symbols[3, :, ext, 0])
    n = int(np.asarray(scen.batch.step_mask[3]).sum())
    assert sym[n - 1] == 2
    assert np.asarray(scen.labels.u_action[3, 0, ext]) == 1


@pytest.mark.mjx
@pytest.mark.timeout(400)
def test_healthy_fleet_rarely_fails():
    # A physics regression guard: with no faults, picks and places must hold. Before the issue-16
    # fixes (docs/fleet.md) this seed gave 25 succeeded, 2 failed, 5 still running at step 160
    # (grasp creep, short creep stops); now 26 / 0 / 6, and no fault-free plan of the 768-robot
    # fleet failed. A solver with 2 iterations (variant iter2) failed 18 of 32 here.
    tr = fleet.simulate_fleet(jax.random.key(11), CFG, n_robots=4 * B, rates=F.FaultRates(0.0, 0.0, 0.0, 0.0),
                              chunk_size=B, progress=False)
    st, am = np.asarray(tr.batch.action_status), np.asarray(tr.batch.action_mask)
    last = np.asarray([st[b][am[b]][-1] for b in range(4 * B)])
    assert np.sum(last == 1) <= 1, f"{np.sum(last == 1)} of {4 * B} healthy plans failed"
    assert np.sum(last == 0) >= 20, f"only {np.sum(last == 0)} of {4 * B} healthy plans succeeded in 160 steps"


@pytest.mark.mjx
@pytest.mark.timeout(400)
def test_fleet_deterministic_roundtrip_resume(tmp_path, scen):
    rates = F.FaultRates(0.3, 0.3, 0.3, 0.3)
    key = jax.random.key(7)
    tr1 = fleet.simulate_fleet(key, CFG, n_robots=B, rates=rates, chunk_size=B, out_dir=tmp_path, progress=False)
    path = tmp_path / "chunk_00000.npz"
    assert path.exists()
    tr2, spec, prov = load_traces(path, SPEC)          # validated read-back
    for a, b in zip(tr1.batch, tr2.batch):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # resume: the finished chunk is reused (file untouched)
    mtime = path.stat().st_mtime_ns
    tr3 = fleet.simulate_fleet(key, CFG, n_robots=B, rates=rates, chunk_size=B, out_dir=tmp_path, progress=False)
    assert path.stat().st_mtime_ns == mtime
    # same seed -> same traces, recomputed without files
    tr4 = fleet.simulate_fleet(key, CFG, n_robots=B, rates=rates, chunk_size=B, progress=False)
    for a, b, c in zip(tr1.batch, tr3.batch, tr4.batch):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    for a, c in zip(tr1.labels, tr4.labels):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    # labels are consistent with masks
    act = np.asarray(tr1.batch.active)
    assert np.all(np.asarray(tr1.labels.z)[~act] == -1)
    assert np.all(np.asarray(tr1.labels.z)[act] >= 0)


@pytest.mark.mjx
@pytest.mark.timeout(300)
def test_mjx_matches_c_mujoco():
    from mujoco import mjx
    m = world.load_model()
    ix = world.index(m)
    N = 150
    ctrl = np.zeros((N, m.nu))
    ctrl[:, ix.ctrl_lift] = 0.035
    ctrl[:, list(ix.ctrl_finger)] = 0.15
    ctrl[50:, list(ix.ctrl_finger)] = 0.0
    ctrl[80:, ix.ctrl_lift] = 0.2
    ctrl[110:, ix.ctrl_drive[0]] = 0.3
    d = mujoco.MjData(m)
    a = ix.obj_q[2]
    d.qpos[a:a + 3] = [0.35, 0.0, 0.035]
    qpos0 = d.qpos.copy()
    c_traj = []
    for t in range(N):
        d.ctrl[:] = ctrl[t]
        mujoco.mj_step(m, d)
        c_traj.append(d.qpos.copy())
    c_traj = np.array(c_traj)
    with jax.enable_x64(False):
        mx = world.put_model(m)
        dx = mjx.make_data(mx)
        dx = jax.tree_util.tree_map(lambda x: x.astype(np.float32) if x.dtype.kind == "f" else x, dx)
        dx = dx.replace(qpos=np.asarray(qpos0, np.float32))

        @jax.jit
        def roll(dx, cs):
            def body(dd, c):
                dd = mjx.step(mx, dd.replace(ctrl=c))
                return dd, dd.qpos
            return jax.lax.scan(body, dx, cs)[1]
        j_traj = np.asarray(roll(dx, np.asarray(ctrl, np.float32)))
    assert np.max(np.abs(j_traj[:, a:a + 3] - c_traj[:, a:a + 3])) < 5e-3   # the held ball, within mm
    assert np.max(np.abs(j_traj[:, :3] - c_traj[:, :3])) < 5e-3
    assert c_traj[-1, a + 2] > 0.15      # lifted and held while driving


@pytest.mark.mjx
@pytest.mark.timeout(60)
def test_bad_input_named_errors():
    ok = P.scenario_plan("I")
    with pytest.raises(ValueError, match=r"plans\[0\]\.actions\[0\]\.target: unknown object 'X'"):
        P.plans_to_arrays([P.SimPlan(ok.objects, (("move_to_obj", "X"),))], 8)
    with pytest.raises(ValueError, match=r"plans\[0\]\.actions\[0\]\.type: unknown action 'fly'"):
        P.plans_to_arrays([P.SimPlan(ok.objects, (("fly", "A"),))], 8)
    with pytest.raises(ValueError, match=r"put_down\(A\) before any pick_up\(A\)"):
        P.plans_to_arrays([P.SimPlan(ok.objects, (("move_to_obj", "A"), ("put_down", "A")))], 8)
    with pytest.raises(ValueError, match=r"objects\[0\].*unknown object class 'cup'"):
        P.plans_to_arrays([P.SimPlan((("A", "cup"),), (("move_to_obj", "A"),))], 8)
    with pytest.raises(ValueError, match=r"FaultRates\.gripper: a rate must be in \[0, 1\]"):
        F.FaultRates(gripper=1.5)
    with pytest.raises(ValueError, match=r"FaultRates\.vision"):
        F.FaultRates(vision=-0.1)
    with pytest.raises(ValueError, match=r"faults\.vis_onset"):
        fleet.simulate(jax.random.key(0), [ok], F.no_faults(2), CFG)


def test_sim_config_impl_checked(monkeypatch):
    with pytest.raises(ValueError, match=r"SimConfig\.impl: one of \('jax', 'warp'\), got 'cuda'"):
        env.SimConfig(impl="cuda")
    monkeypatch.setattr(env.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ValueError, match=r"SimConfig\.impl='warp' needs the warp-lang package"):
        env.SimConfig(impl="warp")


@pytest.mark.mjx
@pytest.mark.timeout(1200)
def test_warp_backend_agrees_with_jax():
    """MJX's Warp implementation (optional: needs warp-lang) runs the same fleet: poses within 1 mm of the
    JAX implementation after 60 observation steps, and (noisy, thresholded) symbols nearly all equal."""
    pytest.importorskip("warp")
    rng = np.random.default_rng(0)
    pa = P.plans_to_arrays(P.random_plans(rng, 4, 1, 1), CFG.max_plan_actions)
    fl = F.sample_faults(rng, pa.in_plan, pa.object_xy, F.FaultRates())
    keys = jax.random.split(jax.random.key(0), 4)
    recs = [env.rollout(env.SimConfig(n_steps=60, impl=impl), pa, fl, keys) for impl in ("jax", "warp")]
    assert np.abs(np.asarray(recs[0].pose) - np.asarray(recs[1].pose)).max() < 1e-3
    assert (np.asarray(recs[0].symbols) == np.asarray(recs[1].symbols)).mean() > 0.95


# ---- the channel table (mjx_env.channels), model variants, passive sensors ----------------------

def test_channel_table_matches_spec():
    """The simulator's channel table and the paper spec agree on every failure type, channel name and
    symbol; a spec asking for a channel or failure type the simulator lacks is refused by name."""
    import dataclasses
    from hhmm_jax.spec import ChannelSpec, FailureTypeSpec
    from mjx_env import channels as ch
    for spec in (paper_spec(), paper_spec(shared_external=False)):
        cmap = ch.channel_map(spec)
        for ft, row in zip(spec.failure_types, cmap):
            table = [c for c in ch.CHANNELS if c.failure_type == ft.name]
            assert [c.name for c in table] == [c.name for c in ft.channels]
            assert [len(c.symbols) for c in table] == [c.n_symbols for c in ft.channels]
            assert [ch.CHANNELS[j].name for j in row] == [c.name for c in ft.channels]
    assert {f.failure_type for f in ch.FAULTS} == set(paper_spec().failure_type_names)
    assert ch.SYMBOL_OFFSETS[-1] == sum(3 if c.per_slot else 1 for c in ch.CHANNELS)
    sp = paper_spec()
    grip = dataclasses.replace(sp.failure_types[2], channels=(ChannelSpec("current", ("ok", "high")),))
    with pytest.raises(ValueError, match=r"failure_types\['gripper'\]\.channels\['current'\]: the simulator has no"):
        ch.channel_map(dataclasses.replace(sp, failure_types=sp.failure_types[:2] + (grip,) + sp.failure_types[3:]))
    loc = dataclasses.replace(sp.failure_types[1], channels=(ChannelSpec("pose_offset", ("small", "large")),))
    with pytest.raises(ValueError, match=r"\['pose_offset'\]\.symbols: \('small', 'large'\) differ"):
        ch.channel_map(dataclasses.replace(sp, failure_types=sp.failure_types[:1] + (loc,) + sp.failure_types[2:]))
    extra = FailureTypeSpec("battery", False, (ChannelSpec("voltage", ("ok", "low")),))
    with pytest.raises(ValueError, match=r"no fault injection for failure type 'battery'"):
        ch.channel_map(dataclasses.replace(sp, failure_types=sp.failure_types + (extra,)))


def test_record_symbols_columns():
    """Each channel's symbols land in its columns of ``Record.symbols`` (oracle: the sensors' functions)."""
    import jax.numpy as jnp
    from mjx_env import channels as ch, sensors as S
    th = S.Thresholds()
    r = ch.Readings(score=jnp.array([0.9, 0.7, 0.5]), visible=jnp.array([True, True, False]),
                    size_ratio=jnp.array([1.0, 1.5, 1.0]), pose_offset=jnp.array(0.1), touch=jnp.array([6.0, 0.2]),
                    expect_grip=jnp.array(True), grip_settling=jnp.array(False), finger_q=jnp.array([0.03, 0.03]), scene_dist=jnp.array([0.05, 0.2, 0.3]),
                    map_in_view=jnp.array([True, True, False]))
    out = np.asarray(ch.record_symbols(r, th))
    assert out.dtype == np.int8 and out.shape == (ch.SYMBOL_OFFSETS[-1],)
    o = dict(zip([c.name for c in ch.CHANNELS], ch.SYMBOL_OFFSETS))
    np.testing.assert_array_equal(out[o["similarity"]:o["similarity"] + 3], [0, 1, -1])
    np.testing.assert_array_equal(out[o["size_conflict"]:o["size_conflict"] + 3], [0, 1, -1])
    assert out[o["pose_offset"]] == 1 and out[o["pressure"]] == 1       # medium offset; one finger weak
    np.testing.assert_array_equal(out[o["scene"]:o["scene"] + 3], [0, 1, -1])


def test_model_variants_by_config():
    """Variants come from ``SimConfig(variant=...)`` / ``world.load_model(variant=...)``, checked by name, and
    never alter the cached base model (the old loader patch modified the cached base model in place)."""
    base_iters = world.load_model().opt.iterations
    assert world.load_model(variant="iter2").opt.iterations == 2
    assert world.load_model(variant="valid").opt.ls_iterations == 4
    assert world.load_model().opt.iterations == base_iters
    assert world.load_model(variant="base") is world.load_model()
    assert env.SimConfig(variant="iter3+cylinder_foot").variant == "iter3+cylinder_foot"
    with pytest.raises(ValueError, match=r"SimConfig\.variant: unknown model variant 'iter9'"):
        env.SimConfig(variant="iter3+iter9")


@pytest.mark.mjx
@pytest.mark.timeout(300)
def test_all_symbols_record_passive_sensors(scen):
    """``extras['all_symbols']`` holds every model's symbols at every step: equal to the batch's on active
    steps, and observed on passive ones too (the gripper's pressure while driving, vision of an object
    that is in view while another is handled)."""
    a = scen.extras["all_symbols"]
    bt = scen.batch
    assert a.dtype == np.int8 and a.shape == np.asarray(bt.symbols).shape
    act = np.asarray(bt.active)[..., None] & np.ones(a.shape[-1], bool)
    np.testing.assert_array_equal(a[act], np.asarray(bt.symbols)[act])
    live = np.asarray(bt.step_mask)[:, :, None] & np.asarray(bt.model_mask)[:, None, :]
    passive = live & ~np.asarray(bt.active)
    assert np.all(a[~live] == -1)
    g = 3      # gripper of the healthy robot 4 (two objects): observed while passive (move_to_obj, move_to_loc)
    assert passive[4, :, g].sum() > 20 and np.all(a[4, passive[4, :, g], g, 0] >= 0)
    vis_a = 0  # vision(A) of robot 4: passive all plan long (the plan handles B); the pin is seen at times
    assert not np.asarray(bt.active)[4, :, vis_a].any() and (a[4, live[4, :, vis_a], vis_a, 0] >= 0).any()


# ---- controller and sensor fixes of issue 16 (pure JAX, no physics) -------------------------------

def _sense(**kw):
    import jax.numpy as jnp
    base = dict(feature=jnp.zeros(3), det_rel=jnp.array([0.6, 0.0]), det_vis=jnp.array(True),
                depth_rel=jnp.array([0.6, 0.0]), depth_world=jnp.array([0.6, 0.0]), depth_z=jnp.array(0.035),
                depth_vis=jnp.array(True), touch=jnp.zeros(2), lift_q=jnp.array(0.3), recognised=jnp.array(True))
    base.update(kw)
    return {k: jnp.asarray(v, jnp.float32 if np.asarray(v).dtype.kind == "f" else None) for k, v in base.items()}


def test_drive_timeouts_fit_the_longest_healthy_drive():
    """An ideal unicycle under the controller's go-to law reaches the farthest object from a zone,
    starting faced away, before move_to_obj's timeout (70 steps timed out 4 healthy robots of 256)."""
    from mjx_env import controller as Cn
    far = np.array([2.2 * np.cos(1.0), 2.2 * np.sin(1.0)])              # the farthest start position
    pose = np.array([world.ZONES_XY[1][0] + 0.35, world.ZONES_XY[1][1], np.pi + np.arctan2(*(far - world.ZONES_XY[1])[::-1])])
    dd = world.GRIP_OFFSET + Cn.STANDOFF + world.OBJECT_RADIUS[1]
    for step in range(int(Cn.PHASES[0, 0])):
        v, w, arrived = (float(x) for x in Cn.goto(pose.astype(np.float32), far.astype(np.float32), dd, 0.5))
        if arrived:
            break
        pose = pose + 0.1 * np.array([v * np.cos(pose[2]), v * np.sin(pose[2]), w])
    assert arrived, f"not arrived after {step + 1} steps"
    assert step + 1 < 0.8 * int(Cn.PHASES[0, 0]) and step + 1 > 70


def test_creep_stops_at_the_grasp_point():
    """The pick-up creep ends only within ~1 cm of the grasp point (it ended up to 3 cm short, and a
    small ball at the fingertips squirted out)."""
    import jax.numpy as jnp
    from mjx_env import controller as Cn
    ctl = Cn.init_ctl(jnp.array([[30.0, 0.0], [30.0, 3.0], [0.95, 0.0]], jnp.float32))     # the small ball ahead
    ctl = ctl._replace(phase=jnp.array(1, jnp.int32), timer=jnp.array(3, jnp.int32))
    for short, moves_on in ((0.025, False), (0.004, True)):
        c = ctl._replace(belief=jnp.array([0.6 - short, 0.0, 0.0], jnp.float32))
        out = Cn.act(c, jnp.array(Cn.PICK_UP), jnp.array(2), _sense(det_vis=False))
        assert int(out[0].phase) == (2 if moves_on else 1), short


def test_lift_command_rate_limited():
    """The lift command leads the lift by at most LIFT_RATE (a step command flung held objects)."""
    import jax.numpy as jnp
    from mjx_env import controller as Cn
    ctl = Cn.init_ctl(jnp.array([[30.0, 0.0], [30.0, 3.0], [0.95, 0.0]], jnp.float32))._replace(
        phase=jnp.array(3, jnp.int32))
    for q in (0.035, 0.2, 0.45):
        cmd = Cn.act(ctl, jnp.array(Cn.PICK_UP), jnp.array(2), _sense(lift_q=q))[1]
        assert abs(float(cmd[2]) - q) <= Cn.LIFT_RATE + 1e-6
    target = world.OBJECT_GRASP_HEIGHT[2] + world.LIFT_UP
    cmd = Cn.act(ctl, jnp.array(Cn.PICK_UP), jnp.array(2), _sense(lift_q=target - 0.01))[1]
    assert abs(float(cmd[2]) - target) < 1e-6


def test_pressure_missing_while_fingers_settle():
    """While the fingers close or open the pressure reading is missing (-1): one finger touches first
    (a healthy closing read 'weak'); a grasp that closed fully on nothing reads nominal (a vision
    fault's missed grasp read 'none', a gripper symptom)."""
    import jax.numpy as jnp
    from mjx_env import sensors as S
    th = S.Thresholds()
    for touch, settle, expect, sym in (([15.0, 15.0], True, False, -1), ([0.0, 7.5], True, True, -1),
                                      ([15.0, 15.0], False, False, 1), ([15.0, 15.0], False, True, 0),
                                      ([0.0, 7.5], False, True, 1), ([0.0, 0.0], False, True, 2),
                                      ([0.0, 0.0], False, False, 0)):
        assert int(S.pressure_symbol(jnp.array(touch), jnp.array(expect), th, jnp.array(settle))) == sym
    # fingers closed fully on nothing (a grasp that missed) read nominal; stopped short (cannot close,
    # or holding with feedback lost) they read 'none'
    for q, sym in (([0.002, 0.004], 0), ([0.06, 0.06], 2), ([0.035, 0.035], 2)):
        assert int(S.pressure_symbol(jnp.zeros(2), jnp.array(True), th, jnp.array(False), jnp.array(q))) == sym


def test_vision_offsets_reach_beyond_the_fingers():
    """Sampled vision faults aim the grasp >= 20 cm beyond the object's edge (at 5-9 cm the closing
    fingers swept a small ball or pin to the centre and grasped it anyway; at 14-16 cm a finger's
    outside pushed it aside, leaving symptoms in the gripper's and External's channels)."""
    rng = np.random.default_rng(0)
    f = F.sample_faults(rng, np.ones((400, 3), bool), np.zeros((400, 3, 2)), F.FaultRates(vision=1.0))
    beyond = np.abs(f.vis_offset) - world.OBJECT_RADIUS[None]
    assert beyond.min() >= F.VIS_OFFSET_BEYOND_EDGE[0] - 1e-6 and beyond.max() <= F.VIS_OFFSET_BEYOND_EDGE[1] + 1e-6
    assert F.VIS_OFFSET_BEYOND_EDGE[0] >= 0.20


@pytest.fixture(scope="module")
def paths(scen):
    """Eight robots (the shape of ``scen``: one compilation): faults' physical paths and healthy symptoms.

    0: small ball, vision fault (low similarity) 20 cm beyond its edge: the grasp misses cleanly.
    1: small ball, vision fault with a confident recognition 20 cm beyond its edge: move_to_obj fails.
    2: scenario I's plan, healthy, an external agent due mid-carry: it waits until the ball is put down.
    3-7: healthy robots (pin, small ball, beach ball, pin, small ball).
    """
    ball = lambda xy, zone="Z2": P.SimPlan((("A", "small_ball"),), (("move_to_obj", "A"), ("pick_up", "A"),
                                                                    ("move_to_loc", zone), ("put_down", "A")), (xy,))
    pin = lambda xy: P.SimPlan((("A", "pin"),), (("move_to_obj", "A"), ("pick_up", "A"), ("move_to_loc", "Z1"),
                                                 ("put_down", "A")), (xy,))
    beach = P.SimPlan((("A", "beach_ball"),), (("move_to_obj", "A"), ("pick_up", "A"), ("move_to_loc", "Z3"),
                                               ("put_down", "A")), ((1.3, 0.5),))
    ps = [ball((1.3, -0.3)), ball((1.3, -0.3)), P.scenario_plan("I"), pin((1.2, 0.4)), ball((1.2, -0.5)),
          beach, pin((1.1, -0.2)), ball((1.0, 0.3), "Z1")]
    sb = world.OBJECT_CLASSES.index("small_ball")
    off = world.OBJECT_RADIUS[sb] + F.VIS_OFFSET_BEYOND_EDGE[0]
    f = F.no_faults(B)
    f = F.set_fault(f, 0, vis_onset=(sb, 0), vis_offset=(sb, off), vis_lowsim=(sb, True))
    f = F.set_fault(f, 1, vis_onset=(sb, 0), vis_offset=(sb, -off), vis_lowsim=(sb, False))
    carry = int(np.asarray(scen.batch.action_end[4, 1])) + 10          # robot 4 of scen: the same plan, healthy
    f = F.set_fault(f, 2, ext_onset=carry, ext_slot=world.OBJECT_CLASSES.index("beach_ball"), ext_remove=True)
    return fleet.simulate(jax.random.key(3), ps, f, CFG), carry


@pytest.mark.mjx
@pytest.mark.timeout(300)
def test_fault_paths_and_healthy_symptoms(paths):
    tr, carry = paths
    assert _actions(tr, 0) == [(MOVE_TO_OBJ, 0)] + [(PICK_UP, 1)] * 3          # the grasp misses
    for m in (2, 3):                                   # ... with no gripper or External symptom
        g = np.asarray(tr.batch.symbols[0, :, m, 0])
        assert np.mean(g[g >= 0] == 0) > 0.95, (m, g[g > 0])
    assert _actions(tr, 1) == [(MOVE_TO_OBJ, 1)]                                # misled approach
    assert _actions(tr, 2) == [(MOVE_TO_OBJ, 0), (PICK_UP, 0), (MOVE_TO_LOC, 0), (PUT_DOWN, 0)]
    assert int(tr.extras["ext_event"][2]) >= int(np.asarray(tr.batch.action_end[2, 3])) - 1 > carry
    a = tr.extras["all_symbols"]
    for b in range(3, 8):
        assert _actions(tr, b) == [(MOVE_TO_OBJ, 0), (PICK_UP, 0), (MOVE_TO_LOC, 0), (PUT_DOWN, 0)], b
        for m, name in ((2, "pressure"), (3, "scene")):              # one object: vision, loc, gripper, external
            s = a[b, :, m, 0]
            assert np.mean(s[s >= 0] == 0) > 0.98, (b, name, s[s > 0])
