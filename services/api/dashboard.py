"""The QC dashboard: one static page over the same API (``/v1/qc/summary``, ``/v1/episodes``)."""

DASHBOARD_HTML = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>MEgoVista QC</title>
<style>
 body{font:14px system-ui,sans-serif;margin:2em;color:#222} h1{font-size:20px}
 table{border-collapse:collapse;margin:1em 0} td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}
 .pass{color:#070}.fail{color:#a00} input{width:28em} section{margin-bottom:1.5em}
</style></head><body>
<h1>MEgoVista &mdash; what passed, what failed and why</h1>
<p>API key (read scope): <input id="key" type="password" placeholder="mgv_...">
 gate: <input id="gate" style="width:10em" placeholder="(any)">
 <button onclick="load()">Load</button></p>
<section><h2>Episodes by state</h2><table id="states"></table></section>
<section><h2>Failing gates</h2><table id="gates"></table></section>
<section><h2>Fitted scale</h2><pre id="scale"></pre></section>
<section><h2>Stage durations (s)</h2><table id="durations"></table></section>
<section><h2>Throughput</h2><table id="through"></table></section>
<section><h2>Latest episodes</h2><table id="episodes"></table></section>
<script>
function rows(el, head, data){const t=document.getElementById(el);t.innerHTML='';
 const h=t.insertRow();head.forEach(x=>{const c=document.createElement('th');c.textContent=x;h.appendChild(c)});
 data.forEach(r=>{const tr=t.insertRow();r.forEach(x=>{tr.insertCell().textContent=(x===null||x===undefined)?'':x})});}
async function api(path){const r=await fetch(path,{headers:{'Authorization':'Bearer '+document.getElementById('key').value}});
 if(!r.ok) throw new Error(path+': '+r.status); return r.json();}
async function load(){
 const g=document.getElementById('gate').value; const q=g?('?gate='+encodeURIComponent(g)):'';
 const s=await api('/v1/qc/summary'+q);
 rows('states',['state','episodes'],Object.entries(s.by_state));
 rows('gates',['gate','episodes failing'],Object.entries(s.by_failing_gate));
 document.getElementById('scale').textContent=JSON.stringify(s.fitted_scale,null,1);
 rows('durations',['stage','count','mean','p50','p95','max'],Object.entries(s.stage_durations_s).map(([k,v])=>[k,v.count,v.mean,v.p50,v.p95,v.max]));
 rows('through',['hour','queued','published','qc_failed','failed'],s.throughput.map(b=>[b.bucket_start,b.queued,b.published,b.qc_failed,b.failed]));
 const e=await api('/v1/episodes?limit=50'+(g?'&gate='+encodeURIComponent(g):''));
 rows('episodes',['id','name','state','created','last error'],e.items.map(x=>[x.id,x.name,x.state,x.created_at,x.last_error?(x.last_error.stage+': '+x.last_error.message):'']));
}
</script></body></html>
"""
