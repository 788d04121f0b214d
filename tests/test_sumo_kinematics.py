"""The planar estimates reduce to the paper's eq. 5 and eq. 8; trajectory-true delivery decides what arrives."""

from dataclasses import dataclass, field

import numpy as np
import pytest

from cvfl.rounds.delivery import MOBILITY_METRICS, deliver
from cvfl.rounds.messages import RoundPlan, VehiclePlan
from cvfl.world.channel import link_lifetime_s, standing_time_s
from cvfl.world.kinematics import disc_exit_time_s, first_break_s, handover_time_s, link_lifetime_xy_s, nearest_cell


@pytest.mark.parametrize(
    "case", [((0, 100, 30, 20), 40.0), ((100, 0, 30, 20), 20.0), ((0, -250, 30, -25), 0.909), ((0, 250, 30, -25), 10.0)]
)
def test_the_planar_link_lifetime_is_eq_8_on_a_line(case):
    (x_k, x_h, v_k, v_h), expected = case
    planar = link_lifetime_xy_s(x_k - x_h, 0.0, v_k - v_h, 0.0, 300.0)
    assert planar == pytest.approx(expected, abs=1e-3)
    assert planar == pytest.approx(link_lifetime_s(x_k, x_h, v_k, v_h, 300.0))


def test_the_planar_standing_time_is_eq_5_on_a_road_through_the_cell_centre():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 2000, 50)
    v = rng.choice([-1, 1], 50) * rng.uniform(15, 35, 50)
    planar = disc_exit_time_s(x, np.zeros(50), v, np.zeros(50), 1000.0, 0.0, 1000.0)
    np.testing.assert_allclose(planar, standing_time_s(x, v, 2000.0))


def test_planar_edge_cases_outside_standing_still_and_crossing():
    assert disc_exit_time_s(1200.0, 0.0, 10.0, 0.0, 0.0, 0.0, 1000.0) == 0.0  # already outside
    assert disc_exit_time_s(10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1000.0) == np.inf  # parked inside
    # across a diameter the other way: 1000 + 500 m at 10 m/s
    assert disc_exit_time_s(500.0, 0.0, -10.0, 0.0, 0.0, 0.0, 1000.0) == pytest.approx(150.0)
    assert link_lifetime_xy_s(0.0, 0.0, 0.0, 0.0, 300.0) == np.inf
    # perpendicular motion: leaves the 300 m disc at sqrt(300² − 100²) / 10
    assert link_lifetime_xy_s(100.0, 0.0, 0.0, 10.0, 300.0) == pytest.approx(np.sqrt(300**2 - 100**2) / 10)


def test_the_handover_estimate_is_the_crossing_of_the_bisector():
    cells = np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 1000.0]])
    # from x = 100 at 10 m/s towards +x: the bisector with cell 1 at x = 500, 40 s later; never nearer cell 2
    assert handover_time_s(np.array([100.0]), np.array([0.0]), np.array([10.0]), np.array([0.0]), np.array([0]), cells)[
        0
    ] == pytest.approx(40.0)
    assert (
        handover_time_s(np.array([100.0]), np.array([0.0]), np.array([-10.0]), np.array([0.0]), np.array([0]), cells)[0]
        == np.inf
    )
    assert (
        handover_time_s(
            np.array([100.0]), np.array([0.0]), np.array([10.0]), np.array([0.0]), np.array([0]), cells[:1]
        )[0]
        == np.inf
    )  # one cell: no handover


def test_first_break_and_nearest_cell():
    broken = np.array([[False, False, True], [True, False, True], [True, False, False]])
    np.testing.assert_array_equal(first_break_s(broken, 0.5), [0.5, np.inf, 0.0])
    index, distance = nearest_cell(
        np.array([0.0, 900.0]), np.array([0.0, 0.0]), np.array([[100.0, 0.0], [1000.0, 0.0]])
    )
    np.testing.assert_array_equal(index, [0, 1])
    np.testing.assert_allclose(distance, [100.0, 100.0])


@dataclass
class FakeTrajectory:
    """A trajectory by hand: times per vehicle and per pair."""

    in_cell_s: np.ndarray
    covered_s: np.ndarray
    pairs: dict = field(default_factory=dict)
    handover: str = "drop"
    backhaul_delay_s: float = 0.01
    round_deadline_s: float = np.inf
    metrics: dict = field(default_factory=lambda: {"n_vehicles_joined": 1, "n_vehicles_left": 2})

    def pair_lifetime_s(self, tx, rx):
        return np.array([self.pairs[(int(k), int(h))] for k, h in zip(tx, rx)])


def _plan() -> RoundPlan:
    return RoundPlan(
        1,
        (
            VehiclePlan(
                0, "head", 0, members=(1, 2), ready_s=1.0, arrival_s=4.0, deadline_s=50.0, collect_deadline_s=3.0
            ),
            VehiclePlan(1, "member", 0, head_id=0, ready_s=1.0, arrival_s=1.5, deadline_s=3.0),
            VehiclePlan(2, "member", 0, head_id=0, ready_s=1.0, arrival_s=2.0, deadline_s=3.0),
            VehiclePlan(3, "direct", 0, ready_s=1.0, arrival_s=2.0, deadline_s=40.0),
        ),
    )


def test_without_a_trajectory_the_plan_is_delivered_as_planned():
    plan = _plan()
    delivered, metrics, late = deliver(plan, None)
    assert delivered == plan
    assert set(metrics) == set(MOBILITY_METRICS) and not any(metrics.values()) and late == {}


def test_the_trajectory_sets_the_deadlines_and_counts_what_it_cost():
    # vehicle 3 really leaves the cell at 1.8 s (planned 40 s): its upload at 2.0 s is lost;
    # member 2's link really breaks at 1.9 s, before its update arrives at 2.0 s; member 1's holds
    trajectory = FakeTrajectory(
        in_cell_s=np.array([60.0, 60.0, 60.0, 1.8]),
        covered_s=np.array([60.0, 60.0, 60.0, 1.8]),
        pairs={(1, 0): 10.0, (2, 0): 1.9},
    )
    delivered, metrics, late = deliver(_plan(), trajectory)
    by_id = delivered.by_id()
    assert by_id[0].deadline_s == 60.0
    assert by_id[1].deadline_s == 3.0  # the head's collection deadline still caps it
    assert by_id[2].deadline_s == 1.9
    assert by_id[3].deadline_s == 1.8
    assert metrics["n_lost_trajectory"] == 2
    assert metrics["n_lost_handover"] == 0
    assert late == {2: "link", 3: "cell"}  # 3 left coverage altogether: no handover
    assert (metrics["n_vehicles_joined"], metrics["n_vehicles_left"]) == (1, 2)


def test_a_handover_mid_upload_loses_it_unless_the_old_cell_forwards_it():
    # the head changes cell at 3 s, still covered until 30 s; its upload arrives at 4 s
    cells = dict(
        in_cell_s=np.array([3.0, 60.0, 60.0, 60.0]),
        covered_s=np.array([30.0, 60.0, 60.0, 60.0]),
        pairs={(1, 0): 10.0, (2, 0): 10.0},
    )
    _, dropped, late = deliver(_plan(), FakeTrajectory(**cells))
    assert (dropped["n_lost_handover"], dropped["n_forwarded"], dropped["n_lost_trajectory"]) == (1, 0, 1)
    assert late == {0: "handover"}
    forwarded_plan, forwarded, late = deliver(_plan(), FakeTrajectory(**cells, handover="forward"))
    head = forwarded_plan.by_id()[0]
    assert head.arrival_s == pytest.approx(4.01) and head.arrival_s <= head.deadline_s
    assert (forwarded["n_lost_handover"], forwarded["n_forwarded"], forwarded["n_lost_trajectory"]) == (0, 1, 0)
    assert late == {}


def test_the_round_deadline_still_caps_the_true_deadlines():
    trajectory = FakeTrajectory(
        in_cell_s=np.full(4, 60.0), covered_s=np.full(4, 60.0), pairs={(1, 0): 9.0, (2, 0): 9.0}, round_deadline_s=3.5
    )
    delivered, _, _ = deliver(_plan(), trajectory)
    assert delivered.by_id()[0].deadline_s == 3.5 and delivered.by_id()[3].deadline_s == 3.5
