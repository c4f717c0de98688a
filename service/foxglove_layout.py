"""A Foxglove layout for one site's log (``moorwatch layout --site ID``; the demo's ships as
``docs/foxglove/moorwatch-demo-layout.json``): plots of the wind (m/s), turbulence intensity
and availability, each component's probabilities and load RMS (by unit), the 3D scene of the
structure (``/<site>/scene``), the alert log (``/<site>/log``) and the raw alert messages.

Plots use each message's log time ("receiveTime" in Foxglove's terms): the event time in
replay and demo logs, when the service received it in live ones (``[mcap] log_time``).
Foxglove's plots have linear axes: the probabilities run 0 to 1 there; the log scale with the
thresholds is in the report and the Rerun view.
"""

from __future__ import annotations

from moorwatch.model.assembly import Structure


def _path(value: str, label: str) -> dict:
    return {"value": value, "enabled": True, "timestampMethod": "receiveTime", "label": label}


def _plot(title: str, paths: list[dict], y_min: float | None = None, y_max: float | None = None) -> dict:
    cfg = {"title": title, "paths": paths, "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True,
           "legendDisplay": "left", "showPlotValuesInLegend": True, "isSynced": True, "xAxisVal": "timestamp",
           "sidebarDimension": 200}
    if y_min is not None:
        cfg["minYValue"] = y_min
    if y_max is not None:
        cfg["maxYValue"] = y_max
    return cfg


def _split(first, second, direction: str, percent: float = 50.0) -> dict:
    return {"first": first, "second": second, "direction": direction, "splitPercentage": percent}


def _stack(ids: list[str], direction: str = "column"):
    if len(ids) == 1:
        return ids[0]
    return _split(ids[0], _stack(ids[1:], direction), direction, 100.0 / len(ids))


def layout(site: str, structure: Structure) -> dict:
    """The layout (Foxglove's JSON) for ``site`` of ``structure``'s components."""
    t = f"/{site}"
    comps = list(zip(structure.output_names, structure.output_units, strict=True))
    tension = [c for c, tension_only in zip(structure.output_names, structure.output_tension_only, strict=True)
               if tension_only]
    sel = '{component=="%s"}'
    panels = {
        "Plot!wind": _plot(f"{site}: wind (m/s)", [
            _path(f"{t}/estimate.mean_speed_m_s", "U mean speed"), _path(f"{t}/estimate.sigma_u_m_s", "sigma_u"),
            _path(f"{t}/estimate.sigma_v_m_s", "sigma_v"), _path(f"{t}/estimate.sigma_w_m_s", "sigma_w")], 0.0),
        "Plot!ratio": _plot(f"{site}: turbulence intensity and availability (-)", [
            _path(f"{t}/estimate.turbulence_intensity", "TI"), _path(f"{t}/estimate.availability", "availability")],
            0.0, 1.05),
        "Plot!overload": _plot(f"{site}: P(overload) within the exposure (-)", [
            _path(f"{t}/loads.components[:]{sel % c}.p_overload", c) for c, _ in comps], 0.0, 1.0),
        "Plot!slack": _plot(f"{site}: P(slack) now (-)", [
            _path(f"{t}/loads.components[:]{sel % c}.p_slack_now", c) for c in tension], 0.0, 1.0),
    }
    for unit in sorted({u for _, u in comps}):
        panels[f"Plot!rms_{unit.replace(' ', '_')}"] = _plot(f"{site}: load RMS ({unit})", [
            _path(f"{t}/loads.components[:]{sel % c}.rms", c) for c, u in comps if u == unit], 0.0)
    panels["3D!scene"] = {"title": f"{site}: structure (green normal, purple slack, orange warning, red critical)",
                          "followTf": site, "scene": {"transforms": {"showLabel": False}},
                          "topics": {f"{t}/scene": {"visible": True}}, "layers": {},
                          "cameraState": {"distance": 90, "perspective": True, "phi": 70, "thetaOffset": 30,
                                          "targetOffset": [20, 0, 0], "fovy": 45, "near": 0.5, "far": 5000}}
    panels["RosOut!log"] = {"title": f"{site}: alerts", "topicToRender": f"{t}/log", "searchTerms": [],
                            "minLogLevel": 1}
    panels["RawMessages!alerts"] = {"topicPath": f"{t}/alerts", "diffEnabled": False, "expansion": "all"}
    plots = [k for k in panels if k.startswith("Plot!")]
    return {
        "configById": panels, "globalVariables": {}, "userNodes": {}, "linkedGlobalVariables": [],
        "playbackConfig": {"speed": 1.0},
        "layout": _split(_stack(plots), _split("3D!scene", _split("RosOut!log", "RawMessages!alerts", "column", 60),
                                               "column", 55), "row", 58),
    }
