// Act with a model folder's policy.onnx in onnxruntime-node, without the service, and get
// the actions the service answers for the same deterministic request and seed.
//   node act.mjs MODEL_DIR OBSERVATIONS_JSON SEED [STEPS] [CANDIDATES]
// OBSERVATIONS_JSON is a batch, e.g. '[[0.1, 0.2, ...]]'; row i uses seed + i, as in a
// batch request to POST /act. Prints {"actions": [[...]], "q_values": [...]}.
import { readFileSync } from "node:fs";
import { join } from "node:path";
import ort from "onnxruntime-node";
import { drawNoise } from "./noise.mjs";

async function main() {
  const [folder, observationsJson, seed, steps, candidates] = process.argv.slice(2);
  if (seed === undefined) {
    console.error("usage: node act.mjs MODEL_DIR OBSERVATIONS_JSON SEED [STEPS] [CANDIDATES]");
    process.exit(2);
  }
  const card = JSON.parse(readFileSync(join(folder, "model.json"), "utf8"));
  const observations = JSON.parse(observationsJson);
  const batch = observations.length;
  const k = Number(steps ?? card.sampler.steps);
  const n = Number(candidates ?? card.sampler.default_candidates);
  if (observations.some((row) => row.length !== card.obs_dim)) throw new Error(`each observation needs ${card.obs_dim} numbers`);
  const { u0 } = drawNoise(BigInt(seed), batch, n, card.act_dim); // deterministic: no tail noise
  const session = await ort.InferenceSession.create(join(folder, "policy.onnx"));
  const out = await session.run({
    obs: new ort.Tensor("float32", Float32Array.from(observations.flat()), [batch, card.obs_dim]),
    noise: new ort.Tensor("float32", u0, [batch, n, card.act_dim]),
    steps: new ort.Tensor("int64", BigInt64Array.from([BigInt(k)]), []),
  });
  const actions = [];
  for (let i = 0; i < batch; i++) actions.push(Array.from(out.action.data.slice(i * card.act_dim, (i + 1) * card.act_dim)));
  console.log(JSON.stringify({ actions, q_values: Array.from(out.q_value.data) }));
}

main().catch((err) => {
  console.error(`error: ${err.message}`);
  process.exit(1);
});
