// Typeset the maths that pymdownx.arithmatex (generic mode) marks up, with the KaTeX copy
// shipped in assets/vendor/katex by `make docs`: no network, so it works from file:// too.
// Inline maths arrive as <span class="arithmatex">\(...\)</span>, blocks as
// <div class="arithmatex">\[...\]</div> (or a bare \begin{env}...\end{env}).
(function () {
  "use strict";
  function typeset(root) {
    root.querySelectorAll(".arithmatex").forEach(function (el) {
      if (el.dataset.katex === "done") return;
      var tex = el.textContent.trim();
      var m = /^\\[([]([\s\S]*)\\[)\]]$/.exec(tex);
      if (m) tex = m[1];
      // throwOnError: false marks a bad formula with .katex-error instead of stopping the
      // page; the docs test fails on any such element.
      katex.render(tex, el, { displayMode: el.tagName === "DIV", throwOnError: false });
      el.dataset.katex = "done";
    });
  }
  if (typeof document$ !== "undefined") {
    document$.subscribe(function () { typeset(document.body); }); // Material's page event
  } else if (document.readyState === "loading") {
    document.addEventListener("DOMContentLoaded", function () { typeset(document.body); });
  } else {
    typeset(document.body);
  }
})();
