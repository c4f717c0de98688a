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


def test_a_batch_of_loads_messages_encodes_to_each_validated_message_byte_for_byte():
    """LoadsBatch.json (every number of a batch through one to_json call, each message filled
    into its site's template) gives the bytes of to_json of the message's plain values and of
    the validated message's model_dump_json: two sites, one without limits on two components,
    values NaN, infinite, negative zero, tiny and huge, lines outside the linear model (their
    validity text), in one batch."""
    import dataclasses
    import math

    import numpy as np
    import pydantic_core

    from moorwatch.model.analysis import LoadColumns
    from moorwatch.model.turbulence import WindState
    from moorwatch.model.wind import WindEstimate
    from moorwatch.service.pipeline.protocol import LoadsMessage
    from moorwatch.service.pipeline.site import LoadsBatch
    from moorwatch.service.pipeline.sites import build_pipelines

    cfg = load_config(None, sites=[{"id": "plain"}, {"id": "few-limits", "exposure_s": 1234.5,
                                                     "limits": {"nose_axial": "none", "line_2": "none"}}])
    pipes = build_pipelines(cfg)
    rng = np.random.default_rng(11)
    n = 7
    batch_pipes = [pipes["plain" if k % 3 else "few-limits"] for k in range(n)]
    o = len(batch_pipes[0].components)
    odd = [math.nan, math.inf, -math.inf, -0.0, 5e-324, 1.7976931348623157e308, 1e-5, 1e16, 123456.789]

    def arr(scale: float) -> np.ndarray:
        x = rng.normal(0.0, scale, (n, o))
        x.flat[rng.choice(n * o, size=len(odd), replace=False)] = odd
        return x

    estimates = [WindEstimate(site=p.settings.site, time_ns=T0 + k * 10**9, start_ns=T0, mean_speed_m_s=12.0,
                              direction_deg=0.0, sigma_u_m_s=1.5, sigma_v_m_s=1.2, sigma_w_m_s=0.6,
                              turbulence_intensity=0.125, count=12000, availability=1.0, integral_time_s=None,
                              length_scale_u_m=None, length_scale_rel_uncertainty=None, sigma_u_rel_uncertainty=None,
                              sufficient=True, flags=(), mean_sensor_m_s=(12.0, 0.0, 0.0), tilt_deg=0.0)
                 for k, p in enumerate(batch_pipes)]
    winds = [WindState(12.0 + k / 3, 1.5, 1.2, 0.6) for k in range(n)]
    static = arr(1e4)
    valid = rng.random((n, o)) > 0.3
    cols = LoadColumns(static, np.abs(arr(1e3)), arr(1e4), np.abs(arr(1.0)), arr(1.0), valid)
    central = tuple(np.clip(arr(0.3), 0.0, 1.0) for _ in range(4))
    band_lo = [np.clip(arr(0.2), 0.0, 1.0) for _ in range(4)]
    band_hi = [np.clip(arr(0.4), 0.0, 1.0) for _ in range(4)]
    has = np.stack([p.has_limit for p in batch_pipes])
    assert not has.all() and has.any() and not valid.all()
    limits = np.stack([p.limits for p in batch_pipes])
    batch = LoadsBatch(batch_pipes, estimates, winds, static, cols, central, band_lo, band_hi, arr(2e4), has, limits)
    for k in range(n):
        fast = batch.json(k)
        assert fast == pydantic_core.to_json(batch.data(k), inf_nan_mode="null")
        assert fast == LoadsMessage.model_validate(batch.data(k)).model_dump_json().encode()
    assert b"null" in batch.json(0) and b"may go slack" in batch.json(0) + batch.json(1)
    # the plain values made row by row (the first few asked for) and over the whole batch at once
    # (a larger batch, every update asked for) are the same; each update's validity by component
    # without the data is the data's
    def thrice(a: np.ndarray) -> np.ndarray:
        return np.vstack([a] * 3)

    big = LoadsBatch(batch_pipes * 3, estimates * 3, winds * 3, thrice(static),
                     LoadColumns(*(thrice(getattr(cols, f.name)) for f in dataclasses.fields(cols))),
                     tuple(map(thrice, central)), list(map(thrice, band_lo)), list(map(thrice, band_hi)),
                     thrice(arr(2e4)), thrice(has), thrice(limits))
    rows = [repr(big.data(k)) for k in range(3 * n)]
    assert big._lists is not None  # past the first few, made at once
    assert rows == [repr(big._row_data(k)) for k in range(3 * n)]
    assert rows[:n] == rows[n:2 * n] == rows[2 * n:]
    for k in range(3 * n):
        assert big.validity(k) == {c["component"]: c["linear_valid"] for c in big.data(k)["components"]}
    # and each component alone (what an alert reads) is the data's entry, NaN and None included
    fresh = LoadsBatch(batch_pipes, estimates, winds, static, cols, central, band_lo, band_hi, arr(2e4), has, limits)
    for k in range(n):
        for c in batch.data(k)["components"]:
            assert repr(batch.component(k, c["component"])) == repr(c)
            assert repr(fresh.component(k, c["component"])) == repr(fresh.data(k)["components"][
                batch_pipes[k].component_index[c["component"]]])
