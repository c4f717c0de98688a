"""Site pipelines from a configuration: no Zenoh and no Rerun here, so that replay and the
pipeline's tests build exactly what the live service builds without either."""

from __future__ import annotations

from moorwatch.model.errors import AnalysisInputError
from moorwatch.model.rules import resolve_limits
from moorwatch.model.wind import QualityConfig
from moorwatch.service.pipeline.config import ServiceConfig, SiteConfig
from moorwatch.service.pipeline.errors import ConfigError
from moorwatch.service.pipeline.modelfile import load_model
from moorwatch.service.pipeline.site import SitePipeline, SiteSettings, default_rules, table_key


def site_settings(sc: SiteConfig, structures: dict | None = None) -> SiteSettings:
    """A site's pipeline settings. ``structures``: a cache of assembled models by model file,
    so that sites of one model share one structure (and one response table)."""
    from moorwatch.model.analysis import prepare

    if structures is not None and sc.model in structures:
        structure = structures[sc.model]
    else:
        structure = prepare(load_model(sc.model))
        if structures is not None:
            structures[sc.model] = structure
    where = f"site {sc.id!r}"
    try:
        limits = resolve_limits(structure.output_names, [("model file", structure.spec.monitoring.limits),
                                                          (where, sc.limits)])
    except AnalysisInputError as exc:
        raise ConfigError(f"{where}: {exc}") from exc
    rules = default_rules(sc.id, structure, limits, (f"{where} alerts", sc.alerts.layer()), (where, sc.rules))
    return SiteSettings(sc.id, structure, limits, sc.rate_hz, sc.heading_deg, sc.window_s, sc.cadence_s,
                        sc.exposure_s, rules=rules, scales=sc.scales, response=sc.response,
                        quality=QualityConfig(max_future_s=sc.max_future_s))


def build_pipelines(cfg: ServiceConfig, structures: dict | None = None) -> dict[str, SitePipeline]:
    """Every configured site's pipeline; sites of one model share its structure and table.
    ``structures``: assembled models by model entry to use instead of reading the files."""
    structures = dict(structures or {})
    tables: dict = {}
    out = {}
    for sc in cfg.sites:
        st = site_settings(sc, structures)
        key = table_key(st)
        pipe = SitePipeline(st, tables.get(key))
        if pipe.table is not None:
            tables[key] = pipe.table
        out[sc.id] = pipe
    return out
