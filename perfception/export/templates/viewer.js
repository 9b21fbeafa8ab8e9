// The scene page's 3D view: the embedded voxels on a 2D canvas (drag to turn,
// wheel to zoom, a colour-mode switch); records the pixels it drew on <body>.
(function(){
  var data = JSON.parse(document.getElementById('points').textContent);
  var cv = document.getElementById('viewer'), ctx = cv.getContext('2d');
  var mode = Object.keys(data.colors)[0], yaw = 0.6, pitch = 0.5, zoom = 1.0, drag = null;
  var sel = document.getElementById('mode');
  Object.keys(data.colors).forEach(function(m){ var o = document.createElement('option'); o.text = m; sel.add(o); });
  sel.onchange = function(){ mode = sel.value; draw(); };
  function draw(){
    var w = cv.width, h = cv.height, n = data.xyz.length / 3, col = data.colors[mode];
    ctx.fillStyle = '#fff'; ctx.fillRect(0, 0, w, h);
    var cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
    var order = [], px = new Float32Array(n), py = new Float32Array(n), pz = new Float32Array(n);
    var s = zoom * 0.45 * Math.min(w, h) / data.radius;
    for (var i = 0; i < n; i++){
      var x = data.xyz[3*i] - data.center[0], y = data.xyz[3*i+1] - data.center[1], z = data.xyz[3*i+2] - data.center[2];
      var x1 = cy*x - sy*y, y1 = sy*x + cy*y;           // turn about z (up)
      var y2 = cp*y1 - sp*z, z2 = sp*y1 + cp*z;          // tilt
      px[i] = w/2 + s*x1; py[i] = h/2 - s*z2; pz[i] = y2; order.push(i);
    }
    order.sort(function(a, b){ return pz[b] - pz[a]; }); // far first
    var r = Math.max(1.5, s * data.voxel);
    for (var k = 0; k < n; k++){
      var j = order[k];
      ctx.fillStyle = 'rgb(' + col[3*j] + ',' + col[3*j+1] + ',' + col[3*j+2] + ')';
      ctx.fillRect(px[j] - r/2, py[j] - r/2, r, r);
    }
    var pix = ctx.getImageData(0, 0, w, h).data, filled = 0;
    for (var q = 0; q < pix.length; q += 4){ if (pix[q] < 250 || pix[q+1] < 250 || pix[q+2] < 250) filled++; }
    document.body.dataset.canvasPixels = filled;
  }
  cv.onmousedown = function(e){ drag = [e.clientX, e.clientY]; };
  window.onmouseup = function(){ drag = null; };
  cv.onmousemove = function(e){ if (!drag) return; yaw += (e.clientX - drag[0]) * 0.01;
    pitch = Math.max(-1.5, Math.min(1.5, pitch + (e.clientY - drag[1]) * 0.01)); drag = [e.clientX, e.clientY]; draw(); };
  cv.onwheel = function(e){ e.preventDefault(); zoom *= Math.exp(-e.deltaY * 0.001); draw(); };
  draw();
})();
