// One observation to the policy service over gRPC (Open Inference Protocol v2), printing the action.
//   cd clients/examples/grpc && npm install && node act.mjs [HOST:PORT] [MODEL]
// The service runs with TRFP_GRPC_PORT set (8001 by convention). The message definitions
// are the repository's protocol/grpc_predict_v2.proto; the observation is all zeros, sized
// from ModelMetadata. Tensors travel as raw little-endian float32 (raw_input_contents).
import { fileURLToPath } from "node:url";
import path from "node:path";
import grpc from "@grpc/grpc-js";
import protoLoader from "@grpc/proto-loader";

const here = path.dirname(fileURLToPath(import.meta.url));
const protoFile = path.join(here, "..", "..", "..", "protocol", "grpc_predict_v2.proto");
const target = process.argv[2] ?? "127.0.0.1:8001";
const model = process.argv[3] ?? "InvertedPendulum-v5";

const definition = protoLoader.loadSync(protoFile, { keepCase: true, longs: Number, defaults: true, oneofs: true });
const { inference } = grpc.loadPackageDefinition(definition);
const client = new inference.GRPCInferenceService(target, grpc.credentials.createInsecure());
const metadata = new grpc.Metadata();
if (process.env.TRFP_API_KEY) metadata.set("x-api-key", process.env.TRFP_API_KEY);
const deadline = () => ({ deadline: Date.now() + 10_000 });

const call = (method, request) =>
  new Promise((resolve, reject) =>
    client[method](request, metadata, deadline(), (err, reply) =>
      err ? reject(new Error(`${method}: ${grpc.status[err.code]} ${err.details}`)) : resolve(reply),
    ),
  );

async function main() {
  const meta = await call("ModelMetadata", { name: model });
  const obsDim = meta.inputs[0].shape.at(-1);
  const observation = new Float32Array(obsDim); // zeros
  const reply = await call("ModelInfer", {
    model_name: model,
    inputs: [{ name: "observation", datatype: "FP32", shape: [1, obsDim] }],
    raw_input_contents: [Buffer.from(observation.buffer)],
    parameters: { steps: { int64_param: 1 }, candidates: { int64_param: 4 } },
  });
  const tensor = (name) => {
    const i = reply.outputs.findIndex((o) => o.name === name);
    const raw = reply.raw_output_contents[i];
    return Array.from(new Float32Array(Uint8Array.from(raw).buffer)); // copied: raw may sit unaligned
  };
  console.log(
    JSON.stringify({
      model: reply.model_name,
      action: tensor("action"),
      q_value: tensor("q_value")[0],
      nfe: reply.parameters.nfe.int64_param,
    }),
  );
  client.close();
}

main().catch((err) => {
  console.error(`error: ${err.message}`);
  process.exit(1);
});
