// Records the turntable video's ready state, duration and error code on <body>.
(function(){
  var v = document.querySelector('video');
  if (!v) return;
  function rec(){ document.body.dataset.videoReadyState = v.readyState; document.body.dataset.videoDuration = v.duration; }
  v.addEventListener('loadeddata', rec); v.addEventListener('canplay', rec);
  v.addEventListener('error', function(){ document.body.dataset.videoError = v.error ? v.error.code : -1; });
  rec();
})();
