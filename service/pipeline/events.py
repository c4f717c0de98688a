"""What the pipeline produces, as wire messages: :class:`Events` (estimates, loads, alert
transitions) and the builders of the estimate and alert messages."""

from __future__ import annotations

from dataclasses import dataclass, field

from moorwatch.model.alerts import Transition
from moorwatch.model.wind import WindEstimate
from moorwatch.service.pipeline.protocol import AlertMessage, EstimateMessage, LoadsMessage, none_if_nan


@dataclass
class Events:
    """What one call produced, in event-time order within each list."""

    estimates: list[EstimateMessage] = field(default_factory=list)
    loads: list[LoadsMessage] = field(default_factory=list)
    alerts: list[AlertMessage] = field(default_factory=list)
    _json: dict[int, bytes] = field(default_factory=dict, repr=False, compare=False)

    def extend(self, other: Events) -> None:
        self.estimates += other.estimates
        self.loads += other.loads
        self.alerts += other.alerts

    def encoded(self, msg: EstimateMessage | LoadsMessage | AlertMessage) -> bytes:
        """A message's JSON, encoded once for every sink that sends it (MCAP, Zenoh)."""
        key = id(msg)
        out = self._json.get(key)
        if out is None:
            out = self._json[key] = msg.model_dump_json().encode()
        return out


def alert_message(site: str, tr: Transition, current: bool = False) -> AlertMessage:
    r = tr.rule
    return AlertMessage(site=site, identity=tr.identity, component=r.component, kind=r.kind, severity=r.severity,
                        from_state=tr.from_state, to_state=tr.to_state, time_ns=tr.time_ns,
                        probability=tr.probability, peak_probability=tr.peak_probability,
                        started_ns=tr.started_ns, ended_ns=tr.ended_ns, current=current)


def estimate_message(e: WindEstimate) -> EstimateMessage:
    return EstimateMessage(
        site=e.site, time_ns=e.time_ns, window_start_ns=e.start_ns, mean_speed_m_s=none_if_nan(e.mean_speed_m_s),
        direction_deg=none_if_nan(e.direction_deg), sigma_u_m_s=none_if_nan(e.sigma_u_m_s),
        sigma_v_m_s=none_if_nan(e.sigma_v_m_s), sigma_w_m_s=none_if_nan(e.sigma_w_m_s),
        turbulence_intensity=none_if_nan(e.turbulence_intensity), count=e.count, availability=e.availability,
        integral_time_s=e.integral_time_s, length_scale_u_m=e.length_scale_u_m,
        length_scale_rel_uncertainty=e.length_scale_rel_uncertainty,
        sigma_u_rel_uncertainty=e.sigma_u_rel_uncertainty, sufficient=e.sufficient, flags=list(e.flags))
