// Renders the OpenAPI document into a plain list of operations (templates/api_docs.html).
// Text only goes in through textContent: nothing from the document is parsed as HTML.
(function () {
  "use strict";
  const root = document.getElementById("operations");

  function el(tag, text, className) {
    const node = document.createElement(tag);
    if (text !== undefined) node.textContent = text;
    if (className) node.className = className;
    return node;
  }

  function schemaText(schema) {
    return schema ? JSON.stringify(schema, null, 2) : "";
  }

  function render(spec) {
    root.replaceChildren();
    const paths = spec.paths || {};
    for (const path of Object.keys(paths).sort()) {
      for (const [method, op] of Object.entries(paths[path])) {
        const section = el("section", undefined, "card");
        section.append(el("h2", method.toUpperCase() + " " + path));
        if (op.summary) section.append(el("p", op.summary));
        if (op.description) section.append(el("p", op.description));
        const params = op.parameters || [];
        if (params.length) {
          const list = el("ul");
          for (const p of params) list.append(el("li", p.name + " (" + p.in + (p.required ? ", required" : "") + ")"));
          section.append(el("h3", "Parameters"), list);
        }
        const body = op.requestBody && op.requestBody.content;
        if (body) {
          for (const [type, content] of Object.entries(body)) {
            section.append(el("h3", "Body: " + type), el("pre", schemaText(content.schema)));
          }
        }
        const answers = el("ul");
        for (const [status, response] of Object.entries(op.responses || {})) {
          answers.append(el("li", status + ": " + (response.description || "")));
        }
        section.append(el("h3", "Responses"), answers);
        root.append(section);
      }
    }
    const schemas = (spec.components && spec.components.schemas) || {};
    if (Object.keys(schemas).length) {
      const section = el("section", undefined, "card");
      section.append(el("h2", "Schemas"));
      for (const name of Object.keys(schemas).sort()) {
        section.append(el("h3", name), el("pre", schemaText(schemas[name])));
      }
      root.append(section);
    }
  }

  fetch(root.dataset.spec, { headers: { accept: "application/json" } })
    .then((response) => {
      if (!response.ok) throw new Error("HTTP " + response.status);
      return response.json();
    })
    .then(render)
    .catch((error) => {
      root.replaceChildren(el("p", "The API description could not be loaded (" + error.message + ")."));
    });
})();
