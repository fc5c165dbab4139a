/* The frame scrubber of a per-frame stage page (capture_pipeline.report): the frame's
   image, a slider, arrow keys, the frame number and timecode, and each per-frame series
   plotted over the frames with a marker at the current one (a click jumps there).
   Static: the data is the page's <script type="application/json" id="scrub-data">. */
(function () {
  'use strict';
  const data = JSON.parse(document.getElementById('scrub-data').textContent);
  const img = document.getElementById('scrub-img');
  const slider = document.getElementById('scrub-slider');
  const frameEl = document.getElementById('scrub-frame');
  const timeEl = document.getElementById('scrub-time');
  const plots = document.getElementById('scrub-plots');
  const n = data.frames.length;
  const W = 640, H = 110, PAD = 34, NS = 'http://www.w3.org/2000/svg';
  let index = 0;
  const markers = [];

  function timecode(frame, fps) {
    const sec = Math.floor(frame / fps + 1e-9);
    const ff = frame - Math.ceil(sec * fps - 1e-9);
    const p = v => String(v).padStart(2, '0');
    return p(Math.floor(sec / 3600)) + ':' + p(Math.floor(sec / 60) % 60) + ':' + p(sec % 60) + ':' + p(ff);
  }
  function x(i) { return PAD + (n > 1 ? i * (W - 2 * PAD) / (n - 1) : (W - 2 * PAD) / 2); }
  function el(tag, attrs, parent) {
    const e = document.createElementNS(NS, tag);
    for (const k in attrs) e.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(e);
    return e;
  }
  function fmt(v) { return v === null ? '\u2014' : Math.abs(v) >= 1e4 || (v !== 0 && Math.abs(v) < 1e-3) ? v.toExponential(3) : (+v.toPrecision(4)).toString(); }

  function show(i) {
    index = Math.max(0, Math.min(n - 1, i));
    const f = data.frames[index];
    img.src = data.images[index];
    img.dataset.frame = f;
    slider.value = index;
    frameEl.textContent = f;
    timeEl.textContent = timecode(f, data.fps);
    for (const m of markers) {
      m.line.setAttribute('x1', x(index)); m.line.setAttribute('x2', x(index));
      const v = m.values[index];
      m.value.textContent = fmt(v) + (m.unit ? ' ' + m.unit : '');
    }
    document.body.dataset.scrubFrame = f;
  }

  for (const s of data.series) {
    const fig = document.createElement('figure');
    fig.className = 'scrub-plot';
    const cap = document.createElement('figcaption');
    const value = document.createElement('span');
    value.className = 'scrub-value';
    cap.textContent = s.label + ': ';
    cap.appendChild(value);
    const svg = el('svg', {viewBox: `0 0 ${W} ${H}`, width: W, height: H, 'data-key': s.key, role: 'img'});
    const vals = s.values.filter(v => v !== null);
    const lo = vals.length ? Math.min(...vals) : 0, hi = vals.length ? Math.max(...vals) : 1;
    const span = hi > lo ? hi - lo : 1;
    const y = v => H - 14 - (v - lo) / span * (H - 28);
    el('rect', {x: 0, y: 0, width: W, height: H, class: 'scrub-bg'}, svg);
    el('text', {x: 2, y: 12, class: 'scrub-axis'}, svg).textContent = fmt(hi);
    el('text', {x: 2, y: H - 4, class: 'scrub-axis'}, svg).textContent = fmt(lo);
    let path = '';
    s.values.forEach((v, i) => { if (v !== null) path += (path && s.values[i - 1] !== null ? ' L' : ' M') + x(i).toFixed(1) + ',' + y(v).toFixed(1); });
    if (path) el('path', {d: path, class: 'scrub-line'}, svg);
    s.values.forEach((v, i) => {
      if (v === null) return;
      const c = el('circle', {cx: x(i), cy: y(v), r: n > 200 ? 1.5 : 3, class: 'scrub-point', 'data-index': i}, svg);
      el('title', {}, c).textContent = 'frame ' + data.frames[i] + ': ' + fmt(v);
    });
    const line = el('line', {x1: x(0), x2: x(0), y1: 0, y2: H, class: 'scrub-marker'}, svg);
    svg.addEventListener('click', ev => {     // the nearest frame to the click
      const r = svg.getBoundingClientRect();
      const sx = (ev.clientX - r.left) * W / r.width;
      show(n > 1 ? Math.round((sx - PAD) * (n - 1) / (W - 2 * PAD)) : 0);
    });
    fig.appendChild(svg);
    fig.appendChild(cap);
    plots.appendChild(fig);
    markers.push({line, value, values: s.values, unit: s.unit});
  }
  slider.addEventListener('input', () => show(+slider.value));
  document.getElementById('scrub-prev').addEventListener('click', () => show(index - 1));
  document.getElementById('scrub-next').addEventListener('click', () => show(index + 1));
  document.addEventListener('keydown', ev => {
    if (ev.key === 'ArrowRight') { show(index + 1); ev.preventDefault(); }
    else if (ev.key === 'ArrowLeft') { show(index - 1); ev.preventDefault(); }
  });
  window.cpScrubber = {show, get index() { return index; }, get frame() { return data.frames[index]; }};
  show(0);
})();
