"""The QC dashboard (``/dashboard``): a small single-page app over the same API and keys.

Plain HTML, CSS and JavaScript with no dependency and no CDN; plots are inline SVG drawn by
:mod:`.charts`. The parts are Python strings (:mod:`.page`, :mod:`.charts`, :mod:`.script`) so
they ship inside the package with no package-data configuration; :data:`DASHBOARD_HTML` is the
whole page, assembled once at import.
"""

from services.api.dashboard.charts import CHARTS_JS
from services.api.dashboard.page import CSS, HTML
from services.api.dashboard.script import APP_JS

DASHBOARD_HTML = HTML.replace("/*CSS*/", CSS).replace("/*JS*/", CHARTS_JS + APP_JS)

__all__ = ["DASHBOARD_HTML"]
