"""What the pipeline produces, as wire messages: :class:`Events` (estimates, loads, alert
transitions) and the builders of the estimate and alert messages."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

from moorwatch.model.alerts import Transition
from moorwatch.model.rules import summary_text
from moorwatch.model.wind import WindEstimate
from moorwatch.service.pipeline.protocol import (
    AlertMessage,
    EstimateRecord,
    LoadsRecord,
    MessageRecord,
    SilenceMessage,
    none_if_nan,
)


@dataclass
class Events:
    """What one call produced, in event-time order within each list."""

    estimates: list[EstimateRecord] = field(default_factory=list)
    loads: list[LoadsRecord] = field(default_factory=list)
    alerts: list[AlertMessage] = field(default_factory=list)
    silences: list[SilenceMessage] = field(default_factory=list)
    _json: dict[int, bytes] = field(default_factory=dict, repr=False, compare=False)

    def extend(self, other: Events) -> None:
        self.estimates += other.estimates
        self.loads += other.loads
        self.alerts += other.alerts
        self.silences += other.silences

    def encoded(self, msg: EstimateRecord | LoadsRecord | AlertMessage | SilenceMessage) -> bytes:
        """A message's JSON, encoded once for every sink that sends it (MCAP, Zenoh)."""
        if isinstance(msg, MessageRecord):
            return msg.json()  # kept on the record
        key = id(msg)
        out = self._json.get(key)
        if out is None:
            out = self._json[key] = msg.model_dump_json().encode()
        return out


def alert_message(site: str, tr: Transition, load: dict | None = None, exposure_s: float = 0.0,
                  current: bool = False, inhibited: bool = False) -> AlertMessage:
    """A transition's message. ``load``: its component's loads at the update as plain values
    (a component of :attr:`LoadsRecord.data`, the fields of ComponentLoad; None: no
    data), for the band of the probability the rule reads and the model's validity."""
    r = tr.rule
    c = r.condition
    band = None
    valid = why = None
    basis, bound = (c.basis, c.bound) if c is not None else ("exposure", "central")
    if load is not None:
        band = load[_BAND[(r.kind, basis)]]
        valid, why = load["linear_valid"], load["validity"]
    summary = ""
    if c is not None:
        summary = summary_text(c, r.severity, tr.probability, band, exposure_s, load["limit"] if load else None,
                               load["unit"] if load else "")
        if valid is False:
            summary += " (outside the linear model: " + (why or "the line may go slack") + ")"
    return AlertMessage(site=site, identity=tr.identity, component=r.component, kind=r.kind, severity=r.severity,
                        from_state=tr.from_state, to_state=tr.to_state, time_ns=tr.time_ns,
                        probability=tr.probability, peak_probability=tr.peak_probability,
                        started_ns=tr.started_ns, ended_ns=tr.ended_ns, current=current,
                        condition=f"{site}/{r.component}/{r.kind}", inhibited=inhibited, basis=basis, bound=bound,
                        band=band, linear_valid=valid, validity=why, summary=summary,
                        labels=dict(c.labels) if c is not None else {}, runbook=c.runbook if c is not None else None)


_BAND = {("overload", "exposure"): "p_overload_band", ("slack", "exposure"): "p_slack_band",
         ("overload", "now"): "p_overload_now_band", ("slack", "now"): "p_slack_now_band"}


def estimate_message(e: WindEstimate) -> EstimateRecord:
    """The estimate's message, made where read (:class:`EstimateRecord`)."""
    return EstimateRecord(site=e.site, time_ns=e.time_ns, source=functools.partial(estimate_data, e))


def estimate_data(e: WindEstimate) -> dict:
    """The estimate's message as plain values, in :class:`EstimateMessage`'s field order (NaN as
    None where the message allows it)."""
    return {"v": 1, "site": e.site, "time_ns": e.time_ns, "window_start_ns": e.start_ns,
            "mean_speed_m_s": none_if_nan(e.mean_speed_m_s), "direction_deg": none_if_nan(e.direction_deg),
            "sigma_u_m_s": none_if_nan(e.sigma_u_m_s), "sigma_v_m_s": none_if_nan(e.sigma_v_m_s),
            "sigma_w_m_s": none_if_nan(e.sigma_w_m_s), "turbulence_intensity": none_if_nan(e.turbulence_intensity),
            "count": e.count, "availability": e.availability, "integral_time_s": e.integral_time_s,
            "length_scale_u_m": e.length_scale_u_m, "length_scale_rel_uncertainty": e.length_scale_rel_uncertainty,
            "sigma_u_rel_uncertainty": e.sigma_u_rel_uncertainty, "sufficient": e.sufficient, "flags": list(e.flags)}
