// Participant forms marked data-inline are sent in the background and the page the server
// answers with (the next one) replaces this one: one request per answer instead of a post
// and a redirect. Without JavaScript the same forms post and redirect as usual.
"use strict";

document.addEventListener("submit", async (event) => {
  const form = event.target;
  if (!(form instanceof HTMLFormElement) || !("inline" in form.dataset)) return;
  event.preventDefault();
  if (form.dataset.sending) return; // a double click sends the answer once
  form.dataset.sending = "yes";
  try {
    const response = await fetch(form.action, {
      method: "POST",
      body: new URLSearchParams(new FormData(form, event.submitter)),
      headers: { "X-Next-Page": "inline" },
      credentials: "same-origin",
    });
    const page = new DOMParser().parseFromString(await response.text(), "text/html");
    const main = page.querySelector("main");
    if (!main) throw new Error(`no page in the answer (HTTP ${response.status})`);
    document.title = page.title;
    document.querySelector("main").replaceWith(main);
    const refresh = page.querySelector('meta[http-equiv="refresh"]');
    if (refresh) document.head.append(refresh); // the done page's return to the platform
    window.scrollTo(0, 0);
    main.querySelector("[autofocus]")?.focus();
  } catch (error) {
    // Network trouble or a non-page answer (503 while the database restarts): post the
    // form the ordinary way, so the browser shows what the server says. Answers are
    // idempotent, so a repeat changes nothing.
    console.warn(error);
    delete form.dataset.inline;
    form.requestSubmit(event.submitter);
  }
});
