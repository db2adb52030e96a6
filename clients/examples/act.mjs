// Post one observation to the policy service with plain fetch (Node 20+) and print the action.
//   node clients/examples/act.mjs [URL] [MODEL]
// The observation is all zeros, sized from the model card (GET /models/{name}).
const url = process.argv[2] ?? "http://127.0.0.1:8000";
const model = process.argv[3] ?? "InvertedPendulum-v5";
const headers = { "Content-Type": "application/json" };
if (process.env.TRFP_API_KEY) headers["X-API-Key"] = process.env.TRFP_API_KEY;

async function main() {
  const cardReply = await fetch(`${url}/models/${model}`, { headers });
  const card = await cardReply.json();
  if (!cardReply.ok) throw new Error(`GET /models/${model}: ${cardReply.status} ${card.error}`);
  const observation = new Array(card.obs_dim).fill(0);
  const reply = await fetch(`${url}/act`, {
    method: "POST",
    headers,
    body: JSON.stringify({ model, observation, steps: 1, candidates: 4 }),
  });
  const body = await reply.json();
  if (!reply.ok) throw new Error(`POST /act: ${reply.status} ${body.error}`);
  console.log(JSON.stringify({ model: body.model, action: body.action, q_value: body.q_value, nfe: body.nfe }));
}

main().catch((err) => {
  console.error(`error: ${err.message}`);
  process.exit(1);
});
