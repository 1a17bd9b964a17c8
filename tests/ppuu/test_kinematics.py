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
