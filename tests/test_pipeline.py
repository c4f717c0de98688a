"""The pure pipeline on the storm scenario: alerts fire with the wind and clear after it."""

from __future__ import annotations

import pytest

from moorwatch.model.synthesis import STORM, scenario_blocks
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.site import SitePipeline
from moorwatch.service.pipeline.sites import site_settings

pytestmark = pytest.mark.timeout(240)
T0 = 1_800_000_000 * 10**9


@pytest.fixture(scope="module")
def storm_events():
    cfg = load_config(None, sites=[{"id": "s", "window_s": 300.0}])
    pipe = SitePipeline(site_settings(cfg.sites[0]))
    alerts, loads, estimates = [], [], []
    for b in scenario_blocks(STORM, 20.0, 7, T0):
        ev = pipe.feed(b)
        alerts += ev.alerts
        loads += ev.loads
        estimates += ev.estimates
    end = T0 + int(STORM.duration_s * 1e9)
    ev = pipe.advance(end + 400 * 10**9)  # the sensor goes quiet
    return pipe, alerts, loads, estimates, ev


def test_overload_alerts_fire_in_the_storm_and_clear_after_it(storm_events):
    _, alerts, *_ = storm_events
    gust_start = T0 + int((300 + 600) * 1e9)
    fired = [a for a in alerts if a.to_state == "firing" and a.kind == "overload"]
    cleared = [a for a in alerts if a.to_state == "normal" and a.from_state == "recovering" and a.kind == "overload"]
    assert fired and cleared
    assert all(a.time_ns > T0 + 300 * 10**9 for a in fired)  # nothing in the calm start
    assert min(a.time_ns for a in cleared) > gust_start
    for a in cleared:
        assert a.ended_ns == a.time_ns and a.started_ns < a.ended_ns and a.peak_probability >= 0.01


def test_probabilities_follow_the_wind(storm_events):
    _, _, loads, _, _ = storm_events
    calm = [ld for ld in loads if ld.wind_m_s < 10]
    storm = [ld for ld in loads if ld.wind_m_s > 26]
    assert calm and storm

    def p(ld, comp):
        return next(c.p_overload for c in ld.components if c.component == comp)

    assert max(p(ld, "nose_lateral") for ld in calm) < min(p(ld, "nose_lateral") for ld in storm)


def test_insufficient_data_is_never_used_and_alerts_go_no_data(storm_events):
    pipe, alerts, loads, estimates, quiet = storm_events
    first_sufficient = next(e.time_ns for e in estimates if e.sufficient)
    assert all(ld.time_ns >= first_sufficient for ld in loads)
    assert len(loads) == sum(1 for e in estimates if e.sufficient and e.mean_speed_m_s > 0.5)
    assert quiet.estimates and not any(e.sufficient for e in quiet.estimates[-5:])
    assert not quiet.loads
    assert {a.to_state for a in quiet.alerts} == {"no_data"}
    assert all(s.state == "no_data" for s in pipe.bank.states)


def test_a_burst_computes_each_site_to_the_bit_as_it_would_alone(tmp_path):
    """The live service computes the loads of a burst of sites together (compute_loads); replay
    computes them one message at a time. Both must give the same numbers, bit for bit, whatever
    the company: sites with other limits and exposures, sites that run the exact analysis
    (estimated scales, response 'exact') and another model in the same batch."""
    import numpy as np

    from moorwatch.model.synthesis import SensorPose, sonic_record, split
    from moorwatch.model.turbulence import WindState
    from moorwatch.service.pipeline.modelfile import default_model_text
    from moorwatch.service.pipeline.site import LoadJob, compute_loads
    from moorwatch.service.pipeline.sites import build_pipelines

    heavier = tmp_path / "heavier.toml"  # another model: 10 % more lift
    text = default_model_text()
    line = next(x for x in text.splitlines() if x.startswith("gross_lift_n"))
    heavier.write_text(text.replace(line, f"gross_lift_n = {1.1 * float(line.split('=')[1])}"))

    sites = [{"id": f"t{i}", "window_s": 30.0, "exposure_s": 300.0 + 100 * i} for i in range(6)]
    sites[1]["limits"] = {"nose_axial": 9000.0, "line_1": 20000.0}
    sites[2]["scales"] = "estimated"
    sites[3]["response"] = "exact"
    sites[4]["model"] = str(heavier)
    cfg = load_config(None, sites=sites)
    burst, alone = build_pipelines(cfg), build_pipelines(cfg)
    rng = np.random.default_rng(5)
    blocks = {s["id"]: split(sonic_record(WindState(8.0 + 2.5 * i, 0.8 + 0.2 * i), 270.0, 20.0, 34, rng,
                                          SensorPose(0.0), T0)[0]) for i, s in enumerate(sites)}
    compared = 0
    for k in range(34):
        jobs, solo = [], []
        for sid in blocks:
            for pipes, out in ((burst, jobs), (alone, solo)):
                pipe = pipes[sid]
                out += [LoadJob(pipe, e) for e in pipe.estimate(blocks[sid][k]).estimates if pipe.needs_loads(e)]
        together = compute_loads(jobs)
        for (pipe, e), (msg, probs) in zip(solo, together, strict=True):
            msg1, probs1 = compute_loads([LoadJob(pipe, e)])[0]
            assert msg1.model_dump_json() == msg.model_dump_json()
            assert probs1.tobytes() == probs.tobytes()
            compared += 1
    assert compared >= 6 * 3
    assert burst["t2"].table is None and burst["t3"].table is None  # the exact path was in the batches
    assert burst["t4"].settings.structure is not burst["t0"].settings.structure
