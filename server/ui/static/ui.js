// The correction form's food search: the choices update as the researcher types (the form
// works without this script: its Search button reloads the page with the choices).
"use strict";
(function () {
  function debounce(fn, ms) {
    let timer = null;
    return function (...args) { clearTimeout(timer); timer = setTimeout(() => fn.apply(this, args), ms); };
  }
  document.addEventListener("DOMContentLoaded", function () {
    const input = document.querySelector("input[data-food-search]");
    const slot = document.getElementById("food-slot");
    if (!input || !slot) return;
    const hidden = document.querySelector("#correction input[name=q]");
    let latest = 0;
    const search = debounce(async function () {
      const q = input.value.trim();
      const ticket = ++latest;
      const response = await fetch("/ui/foods?q=" + encodeURIComponent(q), { credentials: "same-origin" });
      if (!response.ok || ticket !== latest) return;
      slot.innerHTML = await response.text();
      if (hidden) hidden.value = q;
      const food = document.getElementById("kind-food");
      if (q && food) food.checked = true;
    }, 250);
    input.addEventListener("input", search);
  });
})();
