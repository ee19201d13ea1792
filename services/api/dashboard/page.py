"""The dashboard's page shell and its style sheet."""

CSS = r"""
:root { --fg: #212529; --muted: #6c757d; --line: #dee2e6; --bg: #f5f6f8; --card: #fff; --accent: #3b5bdb; }
* { box-sizing: border-box; }
[hidden] { display: none !important; }
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 0; color: var(--fg); background: var(--bg); }
header { display: flex; align-items: center; gap: 1.5em; padding: 0.6em 1.5em; background: #1c2333; color: #fff; }
header .brand { font-weight: 600; font-size: 16px; }
header nav { display: flex; gap: 1em; align-items: center; flex: 1; }
header nav a { color: #cfd6e4; text-decoration: none; padding: 0.2em 0.5em; border-radius: 4px; }
header nav a.active, header nav a:hover { background: #323c55; color: #fff; }
header #who { margin-left: auto; color: #aab3c5; font-size: 12px; }
header button { background: transparent; color: #cfd6e4; border: 1px solid #4a5570; border-radius: 4px; padding: 2px 8px; cursor: pointer; }
main { padding: 1em 1.5em 3em; max-width: 1500px; margin: 0 auto; }
h1 { font-size: 20px; margin: 0 0 0.3em; } h2 { font-size: 15px; margin: 0 0 0.6em; }
a { color: var(--accent); } a.ep-link { white-space: nowrap; }
.card { background: var(--card); border: 1px solid var(--line); border-radius: 8px; padding: 0.9em 1.1em; margin-bottom: 1em; }
.login { max-width: 640px; margin: 4em auto; }
.two { display: grid; grid-template-columns: minmax(0, 1.4fr) minmax(0, 1fr); gap: 1em; }
.list-layout { display: grid; grid-template-columns: minmax(0, 1fr) 390px; gap: 1em; }
@media (max-width: 1100px) { .two, .list-layout { grid-template-columns: 1fr; } }
table.grid { border-collapse: collapse; width: 100%; }
table.grid th, table.grid td { border-bottom: 1px solid var(--line); padding: 5px 8px; text-align: left; vertical-align: top; }
table.grid th { font-weight: 600; color: var(--muted); font-size: 12px; white-space: nowrap; }
table.grid tr.fail td:first-child { border-left: 3px solid #d6336c; }
table.grid tr.pass td:first-child { border-left: 3px solid #2f9e44; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
.mono { font-family: ui-monospace, SFMono-Regular, Menlo, monospace; font-size: 12px; }
.muted { color: var(--muted); } .running { font-size: 12px; }
.error { background: #fff0f3; border: 1px solid #f3a4b8; color: #a61e4d; border-radius: 6px; padding: 0.5em 0.8em; margin: 0.5em 0; }
.error-text { color: #a61e4d; font-size: 12px; } .ok-text { color: #2b8a3e; }
.empty { color: var(--muted); font-style: italic; padding: 1em; background: #f8f9fa; border-radius: 6px; margin: 0; }
.badge { display: inline-block; padding: 1px 8px; border-radius: 10px; font-size: 12px; font-weight: 600; background: #e9ecef; color: #495057; white-space: nowrap; }
.st-published, .v-pass, .st-succeeded { background: #d3f9d8; color: #2b8a3e; }
.st-qc_failed, .v-fail { background: #ffdeeb; color: #a61e4d; }
.st-failed { background: #a61e4d; color: #fff; }
.st-running { background: #d0ebff; color: #1864ab; } .st-queued, .st-pending, .st-uploading { background: #f1f3f5; color: #495057; }
.st-canceled { background: #fff3bf; color: #8f5b00; }
.filters { display: flex; flex-wrap: wrap; gap: 1em; align-items: center; margin-bottom: 0.6em; }
.filters select, .filters input, select, textarea, input { font: inherit; padding: 3px 6px; border: 1px solid #ced4da; border-radius: 4px; }
button { font: inherit; cursor: pointer; border: 1px solid #ced4da; background: #f8f9fa; border-radius: 4px; padding: 3px 10px; }
button:disabled { opacity: 0.5; cursor: default; }
#override-submit { background: var(--accent); color: #fff; border-color: var(--accent); margin-top: 0.5em; }
.chips { display: flex; flex-wrap: wrap; gap: 0.4em; margin-bottom: 0.6em; }
.chip { border-radius: 14px; padding: 2px 10px; font-size: 12px; }
.chip.on { outline: 2px solid var(--accent); }
.sort { border: 0; background: none; padding: 0; color: inherit; font-weight: 600; font-size: 12px; }
.sort.on { color: var(--accent); }
.gate-chip { display: inline-block; background: #fff0f6; color: #a61e4d; border-radius: 4px; padding: 0 6px; margin: 1px 3px 1px 0; font-size: 12px; }
.frame-chip { font-size: 11px; padding: 0 6px; margin: 1px 3px 1px 0; border-radius: 4px; }
.gate-list { margin: 0; padding-left: 1.2em; }
.pager { display: flex; gap: 0.6em; align-items: center; justify-content: flex-end; margin-top: 0.6em; color: var(--muted); }
.progress { position: relative; height: 16px; min-width: 90px; background: #e9ecef; border-radius: 8px; overflow: hidden; }
.progress .fill { position: absolute; inset: 0 auto 0 0; background: #74c0fc; }
.progress span { position: relative; font-size: 11px; padding-left: 6px; line-height: 16px; }
.ep-head .facts { display: flex; flex-wrap: wrap; gap: 0.4em 1.4em; color: var(--muted); margin-bottom: 0.5em; }
.override-note { background: #fff9db; border: 1px solid #ffe066; border-radius: 6px; padding: 0.4em 0.7em; }
details pre { max-height: 260px; overflow: auto; background: #f8f9fa; padding: 0.5em; font-size: 11px; margin: 0.3em 0 0; }
.plots { display: grid; grid-template-columns: repeat(auto-fill, minmax(430px, 1fr)); gap: 1em; align-items: start; }
.plot-box { margin: 0; border: 1px solid var(--line); border-radius: 6px; padding: 0.5em; }
.plot-box figcaption { font-size: 12px; font-weight: 600; margin-bottom: 0.3em; }
svg.plot { width: 100%; max-width: 720px; height: auto; display: block; }
svg.plot .tick { font-size: 10px; fill: #6c757d; } svg.plot .label { font-size: 11px; fill: #495057; }
svg.plot .legend { font-size: 11px; fill: #495057; } svg.plot .note { font-size: 11px; fill: #868e96; font-style: italic; }
.thumb-row { display: flex; flex-wrap: wrap; gap: 0.8em; }
.thumb { margin: 0; font-size: 12px; color: var(--muted); }
.thumb img { display: block; border-radius: 4px; border: 1px solid var(--line); max-width: 240px; }
.thumb img.frame-large { max-width: 480px; }
#js-errors { display: none; }
"""

HTML = r"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>MEgoVista QC</title>
<style>/*CSS*/</style></head>
<body>
<header><span class="brand">MEgoVista QC</span>
 <nav id="nav" hidden><a href="#/episodes" data-route="episodes">Episodes</a><a href="#/fleet" data-route="fleet">Fleet</a>
  <span id="who"></span><button id="sign-out" type="button">Sign out</button></nav></header>
<main id="main"><noscript>The dashboard needs JavaScript.</noscript></main>
<pre id="js-errors"></pre>
<script>/*JS*/</script>
</body></html>
"""
