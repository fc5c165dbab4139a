/* The 4D player (capture_pipeline.report): the aligned mesh with its blended texture,
   played in sync with the subject's audio.  Data arrive as classic scripts (file:// pages
   may not fetch): meta.js calls CP_PLAYER.meta, chunk_<k>.js CP_PLAYER.chunk; vertex
   offsets are int16 steps against the reference, delta-coded per chunk, byte planes,
   deflated (capture_pipeline/report/player.py, pack_frames). */
(function () {
  'use strict';
  const root = document.getElementById('player');
  const base = root.dataset.base;
  const $ = id => document.getElementById(id);
  const audio = $('pl-audio');
  const st = {meta: null, chunks: [], decoded: new Map(), decoding: new Map(), index: -1, want: 0,
              playing: false, renders: 0, openMs: null, clock0: 0, clockIndex: 0, audioOk: !!audio,
              texIndex: -1, lastError: null};
  let renderer, scene, camera, controls, mesh, gtMesh, geom, gtGeom, texture, matTex, matGrey, matGt;
  let vmap, base0, gtBase, step, M, cf;
  let resolveReady;
  const ready = new Promise(r => { resolveReady = r; });

  function bytes(b64) {
    const s = atob(b64), out = new Uint8Array(s.length);
    for (let i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
    return out;
  }
  const f32 = b64 => new Float32Array(bytes(b64).buffer);
  const u32 = b64 => new Uint32Array(bytes(b64).buffer);
  async function inflate(b64) {
    const stream = new Blob([bytes(b64)]).stream().pipeThrough(new DecompressionStream('deflate'));
    return new Uint8Array(await new Response(stream).arrayBuffer());
  }
  async function unpack(b64, n) {       // -> Int16Array (n * M): cumulative frames of the chunk
    const raw = await inflate(b64), N = n * M;
    if (raw.length !== 2 * N) throw new Error('player: chunk holds ' + raw.length + ' bytes, expected ' + 2 * N);
    const q = new Int16Array(N);
    for (let i = 0; i < N; i++) q[i] = (raw[i] | (raw[N + i] << 8)) << 16 >> 16;
    for (let f = 1; f < n; f++) for (let i = f * M, j = (f - 1) * M, e = i + M; i < e; i++, j++) q[i] += q[j];
    return q;
  }
  function load(file) {
    const s = document.createElement('script');
    s.src = base + file;
    s.onerror = () => { st.lastError = 'could not load ' + file; $('pl-status').textContent = st.lastError; };
    document.head.appendChild(s);
  }
  function decode(k) {
    if (st.decoded.has(k)) return Promise.resolve(st.decoded.get(k));
    if (st.decoding.has(k)) return st.decoding.get(k);
    const c = st.chunks[k];
    if (!c) return null;
    const p = (async () => {
      const d = {verts: await unpack(c.verts, c.n), gt: c.gt ? await unpack(c.gt, c.n) : null,
                 pose: f32(c.pose), imgs: []};
      st.decoded.set(k, d);
      st.decoding.delete(k);
      for (const key of st.decoded.keys()) {      // keep the chunks around the playhead
        if (st.decoded.size <= 3) break;
        if (Math.abs(key - k) > 1) st.decoded.delete(key);
      }
      return d;
    })();
    st.decoding.set(k, p);
    return p;
  }

  function timecode(frame, fps) {
    const sec = Math.floor(frame / fps + 1e-9), ff = frame - Math.ceil(sec * fps - 1e-9);
    const p = v => String(v).padStart(2, '0');
    return p(Math.floor(sec / 3600)) + ':' + p(Math.floor(sec / 60) % 60) + ':' + p(sec % 60) + ':' + p(ff);
  }

  function setup(m) {
    st.meta = m;
    step = m.step; M = m.n_vertices * 3; cf = m.chunks.length ? m.chunks[0].n : 1;
    vmap = u32(m.vmap); base0 = f32(m.base); gtBase = m.gt_base ? f32(m.gt_base) : null;
    const canvas = $('pl-canvas');
    renderer = new THREE.WebGLRenderer({canvas, antialias: true, preserveDrawingBuffer: true});
    renderer.setPixelRatio(1);
    scene = new THREE.Scene();
    scene.background = new THREE.Color(0x303338);
    scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 1.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.4);
    sun.position.set(0.3, 0.5, 1);
    scene.add(sun);
    const index = new THREE.BufferAttribute(u32(m.index), 1);
    const uv = new THREE.BufferAttribute(f32(m.uv), 2);
    const mk = () => {
      const g = new THREE.BufferGeometry();
      g.setIndex(index);
      g.setAttribute('uv', uv);
      g.setAttribute('position', new THREE.BufferAttribute(new Float32Array(vmap.length * 3), 3));
      return g;
    };
    geom = mk();
    texture = new THREE.Texture();
    texture.colorSpace = THREE.SRGBColorSpace;
    matTex = new THREE.MeshBasicMaterial({map: texture});
    matGrey = new THREE.MeshLambertMaterial({color: 0xc8b8a8});
    mesh = new THREE.Mesh(geom, m.textured ? matTex : matGrey);
    mesh.matrixAutoUpdate = false;
    scene.add(mesh);
    // the reference shape's box frames the camera; the ground truth stands beside it
    const box = new THREE.Box3().setFromBufferAttribute(new THREE.BufferAttribute(base0, 3));
    const size = box.getSize(new THREE.Vector3()), centre = box.getCenter(new THREE.Vector3());
    if (gtBase) {
      gtGeom = mk();
      matGt = new THREE.MeshLambertMaterial({color: 0x9aa4ae});
      gtMesh = new THREE.Mesh(gtGeom, matGt);
      gtMesh.position.x = size.x * 1.15;
      scene.add(gtMesh);
      centre.x += size.x * 0.575;
    }
    camera = new THREE.PerspectiveCamera(30, canvas.width / canvas.height, 1, 1e5);
    const dist = Math.max(size.x * (gtBase ? 2.3 : 1.2), size.y) / (2 * Math.tan(15 * Math.PI / 180)) * 1.15;
    camera.position.set(centre.x, centre.y, centre.z + dist);
    controls = new THREE.OrbitControls(camera, canvas);
    controls.target.copy(centre);
    controls.update();
    controls.addEventListener('change', render);
    for (const id of ['pl-texture', 'pl-wire', 'pl-pose', 'pl-gt']) if ($(id)) $(id).addEventListener('change', () => { st.index = -1; show(st.want); });
    $('pl-play').addEventListener('click', () => (st.playing ? pause() : play()));
    $('pl-prev').addEventListener('click', () => stepBy(-1));
    $('pl-next').addEventListener('click', () => stepBy(1));
    $('pl-slider').addEventListener('input', () => { pause(); seek(+$('pl-slider').value); });
    document.addEventListener('keydown', ev => {
      if (ev.target && ev.target.tagName === 'INPUT' && ev.target.type === 'number') return;
      if (ev.key === 'ArrowRight') { stepBy(1); ev.preventDefault(); }
      else if (ev.key === 'ArrowLeft') { stepBy(-1); ev.preventDefault(); }
      else if (ev.key === ' ') { (st.playing ? pause() : play()); ev.preventDefault(); }
    });
    if (audio) audio.addEventListener('error', () => { st.audioOk = false; });
    if (m.chunks.length) load(m.chunks[0].file);
  }

  function onChunk(c) {
    st.chunks[c.k] = c;
    if (c.k + 1 < st.meta.chunks.length) load(st.meta.chunks[c.k + 1].file);
    if (c.k === 0) show(0);
    $('pl-status').textContent = (st.chunks.filter(Boolean).length === st.meta.chunks.length) ? 'loaded' : 'loading';
  }

  function fill(attr, q, off, b) {
    const pos = attr.array;
    for (let j = 0, n = vmap.length; j < n; j++) {
      const v = 3 * vmap[j];
      pos[3 * j] = b[v] + q[off + v] * step;
      pos[3 * j + 1] = b[v + 1] + q[off + v + 1] * step;
      pos[3 * j + 2] = b[v + 2] + q[off + v + 2] * step;
    }
    attr.needsUpdate = true;
  }

  function setTexture(c, i) {   // i: frame within the chunk
    if (!st.meta.textured || !$('pl-texture').checked) return;
    const d = st.decoded.get(c.k);
    let img = d.imgs[i];
    if (!img) {
      img = d.imgs[i] = new Image();
      img.src = c.tex[i];
    }
    const apply = () => { texture.image = img; texture.needsUpdate = true; st.texIndex = c.start + i; render(); };
    if (img.complete && img.naturalWidth) apply(); else img.decode().then(apply, () => {});
    const next = d.imgs[i + 1] || (c.tex[i + 1] && (d.imgs[i + 1] = Object.assign(new Image(), {src: c.tex[i + 1]})));
    return next;
  }

  function show(index) {
    const m = st.meta;
    index = Math.max(0, Math.min(m.n_frames - 1, index));
    st.want = index;
    if (index === st.index) return;
    const k = Math.floor(index / cf), c = st.chunks[k];
    if (!c) return;                                 // not loaded yet: keep the last frame
    const d = st.decoded.get(k);
    if (!d) { const p = decode(k); if (p) p.then(() => show(st.want)); return; }
    if (k + 1 < m.chunks.length && st.chunks[k + 1]) decode(k + 1);
    const i = index - c.start;
    fill(geom.attributes.position, d.verts, i * M, base0);
    geom.computeVertexNormals();
    geom.computeBoundingSphere();
    if (gtMesh) {
      gtMesh.visible = $('pl-gt').checked;
      fill(gtGeom.attributes.position, d.gt, i * M, gtBase);
      gtGeom.computeVertexNormals();
      gtGeom.computeBoundingSphere();
    }
    if ($('pl-pose').checked) mesh.matrix.fromArray(d.pose, i * 16).transpose();
    else mesh.matrix.identity();
    const wire = $('pl-wire').checked;
    mesh.material = (m.textured && $('pl-texture').checked) ? matTex : matGrey;
    matTex.wireframe = matGrey.wireframe = wire;
    if (matGt) matGt.wireframe = wire;
    setTexture(c, i);
    st.index = index;
    const f = m.first_frame + index;
    $('pl-frame').textContent = f;
    $('pl-time').textContent = timecode(f, m.fps);
    $('pl-slider').value = index;
    render();
  }

  function render() {
    renderer.render(scene, camera);
    st.renders++;
    if (st.openMs === null && st.index >= 0) {
      st.openMs = performance.now();
      $('pl-open').textContent = (st.openMs / 1000).toFixed(2) + ' s';
      resolveReady(st.openMs);
    }
  }

  function loopRange() {
    const m = st.meta, f0 = m.first_frame;
    if (!$('pl-loop').checked) return [0, m.n_frames - 1];
    const a = Math.max(0, Math.min(m.n_frames - 1, (+$('pl-loop-a').value || f0) - f0));
    const b = Math.max(a, Math.min(m.n_frames - 1, (+$('pl-loop-b').value || f0) - f0));
    return [a, b];
  }
  function clockIndex() {      // the frame the clock is at: the audio's time when it plays
    if (st.audioOk) return Math.floor(audio.currentTime * st.meta.fps + 1e-6);
    return st.clockIndex + Math.floor((performance.now() - st.clock0) / 1000 * st.meta.fps);
  }
  function seek(index) {
    index = Math.max(0, Math.min(st.meta.n_frames - 1, index));
    if (st.audioOk) audio.currentTime = (index + 0.5) / st.meta.fps;
    st.clockIndex = index; st.clock0 = performance.now();
    show(index);
  }
  function tick() {
    if (!st.playing) return;
    const [a, b] = loopRange();
    let i = clockIndex();
    if (i > b || i < a) {
      if ($('pl-loop').checked || i < a) { seek(a); i = a; }
      else { pause(); i = b; }
    }
    show(i);
  }
  function play() {
    if (!st.meta || st.playing) return;
    const [a, b] = loopRange();
    if (st.want < a || st.want >= b) seek(a); else seek(st.want);
    st.playing = true;
    // half-frame timer, not requestAnimationFrame: a hidden or busy page throttles frames
    // to a few a second, and the shown frame would fall behind the audio
    st.timer = setInterval(tick, 500 / st.meta.fps);
    $('pl-play').textContent = 'pause';
    if (st.audioOk) {
      const p = audio.play();
      if (p) p.catch(() => { st.audioOk = false; st.clockIndex = st.want; st.clock0 = performance.now(); });
    }
  }
  function pause() {
    st.playing = false;
    clearInterval(st.timer);
    $('pl-play').textContent = 'play';
    if (audio) audio.pause();
  }
  function stepBy(d) { pause(); seek(st.want + d); }

  window.CP_PLAYER = {meta: setup, chunk: onChunk};
  window.cpPlayer = {
    ready, play, pause, step: stepBy, seek,
    state: () => ({index: st.index, frame: st.meta ? st.meta.first_frame + st.index : null,
                   playing: st.playing, audioTime: audio ? audio.currentTime : null, audioOk: st.audioOk,
                   fps: st.meta ? st.meta.fps : null, renders: st.renders, openMs: st.openMs,
                   chunks: st.chunks.filter(Boolean).length, nChunks: st.meta ? st.meta.chunks.length : null,
                   texFrame: st.texIndex, error: st.lastError})
  };
  load(root.dataset.meta.split('/').pop());
})();
