// Builds dist/ with esbuild: an ES module for bundlers (jspsych stays an import) and a
// browser script for a plain <script> tag after jsPsych's own (jspsych is the global
// jsPsychModule there), defining jsPsychProtocommCaption and jsPsychProtocommToken.
import * as esbuild from "esbuild";

const common = { entryPoints: ["src/index.js"], bundle: true, target: "es2020", logLevel: "warning" };

/** `import ... from "jspsych"` read from the global that jsPsych's browser build defines. */
const jspsychGlobal = {
  name: "jspsych-global",
  setup(build) {
    build.onResolve({ filter: /^jspsych$/ }, () => ({ path: "jspsych", namespace: "global" }));
    build.onLoad({ filter: /.*/, namespace: "global" }, () => ({
      contents: "module.exports = jsPsychModule;",
      loader: "js",
    }));
  },
};

const browser = {
  ...common,
  format: "iife",
  globalName: "jsPsychProtocomm",
  plugins: [jspsychGlobal],
  footer: {
    js:
      "var jsPsychProtocommCaption = jsPsychProtocomm.ProtocommCaptionPlugin;\n" +
      "var jsPsychProtocommToken = jsPsychProtocomm.ProtocommTokenPlugin;",
  },
};

await Promise.all([
  esbuild.build({ ...common, format: "esm", external: ["jspsych"], outfile: "dist/index.js" }),
  esbuild.build({ ...browser, outfile: "dist/index.browser.js" }),
  esbuild.build({ ...browser, minify: true, sourcemap: true, outfile: "dist/index.browser.min.js" }),
]);
