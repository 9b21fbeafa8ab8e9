// Counts uncaught script errors on <body> (data-js-errors).
document.body.dataset.jsErrors = 0;
window.onerror = function(){ document.body.dataset.jsErrors = Number(document.body.dataset.jsErrors) + 1; };
