import math

import torch

from ppuu import kinematics as km


def _state(x=0.0, y=0.0, theta=0.0, v=10.0, dtype=torch.float64):
    return torch.tensor([x, y, math.cos(theta), math.sin(theta), v], dtype=dtype)


def test_step_matches_the_paper_equations():
    s = _state(1.0, 2.0, 0.0, 10.0)
    nxt = km.step(s, torch.tensor([2.0, 0.5], dtype=torch.float64))
    # x += v ux dt, y += v uy dt, v += a0 dt, u = unit(u + a1 dt (-uy, ux)): left turn for a1 > 0
    assert torch.allclose(nxt[:2], torch.tensor([2.0, 2.0], dtype=torch.float64))
    assert math.isclose(nxt[4].item(), 10.2)
    expected = torch.tensor([1.0, 0.05], dtype=torch.float64)
    expected = expected / expected.norm()
    assert torch.allclose(nxt[2:4], expected)
    assert nxt[3] > 0  # turned left (counter-clockwise) in the y-left world frame


def test_rollout_closed_form_equals_stepwise():
    torch.manual_seed(0)
    s0 = torch.stack([_state(0, 0, 0.3, 12.0), _state(5, -3, -0.2, 25.0)])
    actions = torch.randn(2, 30, 2, dtype=torch.float64) * torch.tensor([1.5, 0.2], dtype=torch.float64)
    fast = km.rollout(s0, actions)
    slow = km.rollout_stepwise(s0, actions)
    assert fast.shape == (2, 30, 5)
    assert torch.allclose(fast, slow, atol=1e-9)


def test_zero_action_keeps_heading_and_speed():
    s0 = _state(0, 0, 0.1, 20.0)
    states = km.rollout(s0, torch.zeros(30, 2, dtype=torch.float64))
    assert torch.equal(states[:, 2:], s0[2:].expand(30, 3))
    assert torch.allclose(states[-1, :2], s0[:2] + 30 * 0.1 * 20.0 * s0[2:4])


def test_forward_of_inverse_reproduces_a_logged_track():
    # A lane change with braking: rear-centre positions at 10 Hz.
    t = torch.arange(80, dtype=torch.float64) * 0.1
    x = 15.0 * t - 0.4 * t**2
    y = -1.85 - 3.7 * 0.5 * (1 - torch.cos(torch.pi * torch.clamp((t - 2) / 4, 0, 1)))
    positions = torch.stack([x, y], dim=1)
    states = km.states_from_positions(positions)
    actions = km.inverse(states)
    replayed = km.rollout(states[0], actions)
    assert torch.allclose(replayed, states[1:], atol=1e-9)
    assert torch.allclose(replayed[:, :2], positions[1:-1], atol=1e-9)


def test_standstill_keeps_the_previous_heading():
    positions = torch.tensor([[0.0, 0.0], [1.0, 1.0], [1.0, 1.0], [1.0, 1.0], [2.0, 1.0]],
                             dtype=torch.float64)
    states = km.states_from_positions(positions)
    h = 1 / math.sqrt(2)
    assert torch.allclose(states[1, 2:4], torch.tensor([h, h], dtype=torch.float64))
    assert states[1, 4] == 0
    replayed = km.rollout(states[0], km.inverse(states))
    assert torch.allclose(replayed[:, :2], positions[1:-1], atol=1e-12)


def test_rollout_is_differentiable():
    s0 = _state(0, 0, 0.0, 10.0).unsqueeze(0)
    actions = torch.zeros(1, 5, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a: km.rollout(s0, a), (actions,))


def test_sideways_creep_keeps_the_heading_and_stays_consistent():
    # Forward at 10 m/s, then a creep: 1 cm forward and 3 cm sideways per frame, then forward again.
    pts = [[0.0, 0.0]]
    for k in range(12):
        dx, dy = (1.0, 0.0) if k < 4 or k >= 8 else (0.01, 0.03)
        pts.append([pts[-1][0] + dx, pts[-1][1] + dy])
    positions = torch.tensor(pts, dtype=torch.float64)
    states = km.states_from_positions(positions, min_speed=0.5)
    assert torch.allclose(states[:, 2:4], torch.tensor([1.0, 0.0], dtype=torch.float64).expand(12, 2))
    replayed = km.rollout(states[0], km.inverse(states))
    assert torch.allclose(replayed, states[1:], atol=1e-9)
    # Only the sideways residue (4 x 3 cm) is lost.
    assert torch.allclose(states[-1, :2], positions[-2] - torch.tensor([0.0, 0.12], dtype=torch.float64))


def test_given_headings_and_turn_limit_keep_states_consistent():
    # A rear point that swings sideways as the logged heading flips by 30 deg in one frame.
    positions = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.9, 0.5], [3.8, 1.0], [4.7, 1.5]],
                             dtype=torch.float64)
    theta = torch.tensor([0.0, 0.0, 0.0, 0.5, 0.5, 0.5], dtype=torch.float64)
    headings = torch.stack([torch.cos(theta), torch.sin(theta)], -1)
    states = km.states_from_positions(positions, headings=headings, max_turn=1.0)
    turn = torch.diff(torch.atan2(states[:, 3], states[:, 2]))
    assert float(turn.abs().max()) <= math.atan(0.1) + 1e-12
    replayed = km.rollout(states[0], km.inverse(states))
    assert torch.allclose(replayed, states[1:], atol=1e-9)


def _limit_turns_stepwise(heading: torch.Tensor, max_step: float) -> torch.Tensor:
    """The turn limiter written as its definition: one tensor operation per frame."""
    theta = torch.atan2(heading[..., 1], heading[..., 0])
    out = theta.clone()
    for t in range(1, theta.shape[-1]):
        d = torch.remainder(theta[..., t] - out[..., t - 1] + math.pi, 2 * math.pi) - math.pi
        out[..., t] = out[..., t - 1] + d.clamp(-max_step, max_step)
    return torch.stack([torch.cos(out), torch.sin(out)], dim=-1)


def test_turn_limiter_is_bit_identical_to_its_stepwise_definition():
    # Logged headings with jitter, occasional flips (clamped for several frames) and wraps past +-pi:
    # the fast path (Python floats) and the batched path must give the stepwise result bit for bit,
    # since the dataset's states and the test-ego list are built from them.
    g = torch.Generator().manual_seed(3)
    max_step = math.atan(km.TURN_BOUND * km.DT)
    rows = []
    for _ in range(40):
        steps = torch.randn(500, generator=g, dtype=torch.float64) * 0.1
        steps[torch.rand(500, generator=g) < 0.02] += 3.0
        rows.append(torch.cumsum(steps, 0))
    theta = torch.stack(rows)
    headings = torch.stack([theta.cos(), theta.sin()], -1)  # (40, 500, 2)
    want = _limit_turns_stepwise(headings, max_step)
    assert not torch.equal(want, headings)  # the limiter did clamp
    for one in range(3):
        assert torch.equal(km._limit_turns(headings[one], max_step), want[one])
    assert torch.equal(km._limit_turns(headings, max_step), want)  # <= _SCALAR_ROWS rows: floats
    many = headings.repeat(2, 1, 1)  # more rows than _SCALAR_ROWS: the batched tensor path
    assert many.shape[0] > km._SCALAR_ROWS
    assert torch.equal(km._limit_turns(many, max_step), want.repeat(2, 1, 1))

