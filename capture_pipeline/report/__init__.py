"""Static HTML QA reports of stored stage results (see :mod:`capture_pipeline.report.html`)."""

from capture_pipeline.report.html import Page, Site, render_single, render_site, slug

__all__ = ["Page", "Site", "render_site", "render_single", "slug"]
