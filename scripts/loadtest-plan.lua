-- wrk script: POST the README's first plan request to /v1/robots/<robot>/plans.
-- DYNAMICS=model (default: the seeded, active model) or DYNAMICS=known (rigid-body ground truth).
local dynamics = os.getenv("DYNAMICS") or "model"
wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
wrk.body = '{"start":[0,0.2,-0.8,-0.5,0.3,-1.0],"goal":[1.2,1.0,0.0,0.6,1.2,1.5],'
  .. '"duration_s":3.0,"dynamics":"' .. dynamics .. '"}'
