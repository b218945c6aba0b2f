"""Progress beside interventions: how far a model drove itself as a share of the expert's
distance on the same starts (experiments.paper_report.progress_share)."""

from experiments.paper_report import progress_share


class Ev:
    def __init__(self, distances: dict, scene: str = "urban"):
        self.rollouts = [{"scene": scene, "location": f"{scene}/test-{loc}", "rollout": r, "distance_m": d}
                         for (loc, r), d in distances.items()]


def test_progress_is_the_share_of_the_experts_distance_on_the_shared_starts():
    expert = Ev({(0, 0): 400.0, (0, 1): 600.0, (1, 0): 500.0})
    stands = Ev({(0, 0): 40.0, (0, 1): 60.0})                    # drove a tenth, on two of the starts
    assert abs(progress_share(stands, expert, "urban") - 0.1) < 1e-12
    assert progress_share(expert, expert, "urban") == 1.0
    assert progress_share(stands, expert, "highway") is None        # no shared start there
    assert progress_share(stands, Ev({(0, 0): 0.0}), "urban") is None


def test_the_main_job_and_the_claim_scales_drive_one_protocol():
    from experiments.study import MIN_CLAIM_MINUTES, SCALES
    from ocdrive_agents.evaluation.protocol import STANDARD

    assert STANDARD.minutes == MIN_CLAIM_MINUTES and STANDARD.minutes * 60 > STANDARD.hard_stuck_s
    assert (SCALES["medium"].rollouts, SCALES["medium"].minutes) == (STANDARD.rollouts, STANDARD.minutes)
    assert all(s.minutes >= MIN_CLAIM_MINUTES and s.dagger_eval_minutes >= MIN_CLAIM_MINUTES
               for name, s in SCALES.items() if name != "tiny")
