# ArcScan rig protocol v1 and hostd's job API as AsyncAPI 3. Rig prose, state machine and error
# table: spec.md; the job API's ops and fields: the hostd section of README.md.
# Payload schemas live in schemas/ (JSON Schema 2020-12); this file only wires them to channels.
# Each `examples:` is one line of JSON (JSON is YAML), so tests check them without a YAML reader.
asyncapi: 3.0.0
info:
  title: ArcScan rig protocol
  version: 1.0.0
  description: |
    One rig (an ESP8266 driving a stepper arc and a servo turntable, or rig-sim) and its hosts
    talk over MQTT 3.1.1 with JSON payloads under `arcscan/v1/<rig_id>/`. The host sends
    targets in degrees; the rig owns motion and safety and refuses what is unsafe with a named
    error code. Every cmd gets exactly one ack at once; completion comes later as an event.
  license:
    name: MIT
defaultContentType: application/json

servers:
  embedded:
    host: 127.0.0.1:1883
    protocol: mqtt
    protocolVersion: 3.1.1
    description: hostd's private mosquitto on loopback (the port is chosen at start)

channels:
  status:
    address: arcscan/v1/{rig_id}/status
    description: >-
      Presence, retained. The rig (client id `arcscan-rig-<rig_id>`, keepalive 10 s, clean
      session) publishes `online` on every connect; `offline` is its last will, and a rig that
      shuts down cleanly publishes it itself.
    parameters:
      rig_id:
        $ref: '#/components/parameters/rig_id'
    messages:
      status:
        $ref: '#/components/messages/status'
  cmd:
    address: arcscan/v1/{rig_id}/cmd
    description: >-
      Host -> rig commands, QoS 1, at most 512 bytes and 64 JSON tokens. A repeated id (one of
      the last 16) gets the same ack again and is never run twice. Commands sent while the rig
      is away are not queued (clean session): resend them. Order of checks: spec.md.
    parameters:
      rig_id:
        $ref: '#/components/parameters/rig_id'
    messages:
      ping: {$ref: '#/components/messages/cmd_ping'}
      home: {$ref: '#/components/messages/cmd_home'}
      move: {$ref: '#/components/messages/cmd_move'}
      stop: {$ref: '#/components/messages/cmd_stop'}
      estop: {$ref: '#/components/messages/cmd_estop'}
      reset: {$ref: '#/components/messages/cmd_reset'}
      get_config: {$ref: '#/components/messages/cmd_get_config'}
      set_config: {$ref: '#/components/messages/cmd_set_config'}
  ack:
    address: arcscan/v1/{rig_id}/ack
    description: >-
      Rig -> host, exactly one per cmd, published at once and before any event the command
      causes. QoS 0 (PubSubClient publishes only QoS 0), so a host resends with the same id.
    parameters:
      rig_id:
        $ref: '#/components/parameters/rig_id'
    messages:
      ack: {$ref: '#/components/messages/ack'}
  event:
    address: arcscan/v1/{rig_id}/event
    description: Rig -> host completions and faults, QoS 0.
    parameters:
      rig_id:
        $ref: '#/components/parameters/rig_id'
    messages:
      arrived: {$ref: '#/components/messages/event_arrived'}
      homed: {$ref: '#/components/messages/event_homed'}
      stopped: {$ref: '#/components/messages/event_stopped'}
      estop: {$ref: '#/components/messages/event_estop'}
      fault: {$ref: '#/components/messages/event_fault'}
      boot: {$ref: '#/components/messages/event_boot'}
  state:
    address: arcscan/v1/{rig_id}/state
    description: Rig -> host state report, retained; on every change, at 5 Hz while moving, and every 5 s as a heartbeat.
    parameters:
      rig_id:
        $ref: '#/components/parameters/rig_id'
    messages:
      state: {$ref: '#/components/messages/state'}
  hostdCmd:
    address: arcscan/v1/hostd/cmd
    description: >-
      Scripts and the CLI -> hostd job requests, QoS 1. A job is stages: capture -> train ->
      evaluate -> export, then mesh when asked (radiance child processes), and poses between
      capture and train when asked (arcscan poses refine; refused, it is skipped and the training
      reads the rig's poses); every field is
      checked at the request and a refused request queues nothing. Two queues: the rig captures one job while the CPU trains
      another ([pipeline] max_trainings at once).
    messages:
      start: {$ref: '#/components/messages/hostd_cmd_start'}
      train: {$ref: '#/components/messages/hostd_cmd_train'}
      pause: {$ref: '#/components/messages/hostd_cmd_pause'}
      resume: {$ref: '#/components/messages/hostd_cmd_resume'}
      cancel: {$ref: '#/components/messages/hostd_cmd_cancel'}
      status: {$ref: '#/components/messages/hostd_cmd_status'}
      list: {$ref: '#/components/messages/hostd_cmd_list'}
  hostdAck:
    address: arcscan/v1/hostd/ack
    description: hostd -> clients, exactly one per request, QoS 1 (id null when it could not be read); a repeated id of start, train, pause, resume or cancel gets the first ack again and is not carried out twice.
    messages:
      ack: {$ref: '#/components/messages/hostd_ack'}
  hostdProgress:
    address: arcscan/v1/hostd/progress
    description: hostd -> clients while a stage runs, QoS 1, not retained.
    messages:
      progress: {$ref: '#/components/messages/hostd_progress'}
  hostdJob:
    address: arcscan/v1/hostd/job/{job_id}
    description: hostd -> clients, the job's whole record (stages, run folder, PSNR/SSIM, ONNX paths), retained, on every state change.
    parameters:
      job_id:
        $ref: '#/components/parameters/job_id'
    messages:
      job: {$ref: '#/components/messages/hostd_job'}
  hostdStatus:
    address: arcscan/v1/hostd/status
    description: Presence of hostd, retained; `offline` is its last will.
    messages:
      status: {$ref: '#/components/messages/status'}
  # A hostd with an id (`[hostd] id`, `hostd run --hostd-id`) serves the same job API under
  # arcscan/v1/hostd/{hostd_id}/, so several hostds share one broker; one without an id serves the
  # channels above. A hostd refuses to start on a root a live hostd already serves (retained
  # status online and a status request answered).
  hostdIdCmd:
    address: arcscan/v1/hostd/{hostd_id}/cmd
    description: As hostdCmd, for the hostd with this id.
    parameters:
      hostd_id:
        $ref: '#/components/parameters/hostd_id'
    messages:
      start: {$ref: '#/components/messages/hostd_cmd_start'}
      train: {$ref: '#/components/messages/hostd_cmd_train'}
      pause: {$ref: '#/components/messages/hostd_cmd_pause'}
      resume: {$ref: '#/components/messages/hostd_cmd_resume'}
      cancel: {$ref: '#/components/messages/hostd_cmd_cancel'}
      status: {$ref: '#/components/messages/hostd_cmd_status'}
      list: {$ref: '#/components/messages/hostd_cmd_list'}
  hostdIdAck:
    address: arcscan/v1/hostd/{hostd_id}/ack
    description: As hostdAck, for the hostd with this id.
    parameters:
      hostd_id:
        $ref: '#/components/parameters/hostd_id'
    messages:
      ack: {$ref: '#/components/messages/hostd_ack'}
  hostdIdProgress:
    address: arcscan/v1/hostd/{hostd_id}/progress
    description: As hostdProgress, for the hostd with this id.
    parameters:
      hostd_id:
        $ref: '#/components/parameters/hostd_id'
    messages:
      progress: {$ref: '#/components/messages/hostd_progress'}
  hostdIdJob:
    address: arcscan/v1/hostd/{hostd_id}/job/{job_id}
    description: As hostdJob, for the hostd with this id.
    parameters:
      hostd_id:
        $ref: '#/components/parameters/hostd_id'
      job_id:
        $ref: '#/components/parameters/job_id'
    messages:
      job: {$ref: '#/components/messages/hostd_job'}
  hostdIdStatus:
    address: arcscan/v1/hostd/{hostd_id}/status
    description: As hostdStatus, for the hostd with this id.
    parameters:
      hostd_id:
        $ref: '#/components/parameters/hostd_id'
    messages:
      status: {$ref: '#/components/messages/status'}

operations:
  hostdRequest:
    action: receive
    channel: {$ref: '#/channels/hostdCmd'}
    summary: hostd receives one job request.
    bindings:
      mqtt: {qos: 1, retain: false}
    reply:
      channel: {$ref: '#/channels/hostdAck'}
      messages:
        - $ref: '#/channels/hostdAck/messages/ack'
  hostdSendAck:
    action: send
    channel: {$ref: '#/channels/hostdAck'}
    summary: hostd answers every request, refused ones with an error code and a message.
    bindings:
      mqtt: {qos: 1, retain: false}
  hostdSendProgress:
    action: send
    channel: {$ref: '#/channels/hostdProgress'}
    summary: hostd reports a running stage (views, training steps or seconds, ETA, PSNR).
    bindings:
      mqtt: {qos: 1, retain: false}
  hostdSendJob:
    action: send
    channel: {$ref: '#/channels/hostdJob'}
    summary: hostd publishes a job's record whenever the job or one of its stages changes state.
    bindings:
      mqtt: {qos: 1, retain: true}
  hostdSendStatus:
    action: send
    channel: {$ref: '#/channels/hostdStatus'}
    summary: hostd announces itself online; its will is offline.
    bindings:
      mqtt: {qos: 1, retain: true}
  hostdIdRequest:
    action: receive
    channel: {$ref: '#/channels/hostdIdCmd'}
    summary: The hostd with this id receives one job request.
    bindings:
      mqtt: {qos: 1, retain: false}
    reply:
      channel: {$ref: '#/channels/hostdIdAck'}
      messages:
        - $ref: '#/channels/hostdIdAck/messages/ack'
  hostdIdSendAck:
    action: send
    channel: {$ref: '#/channels/hostdIdAck'}
    summary: As hostdSendAck, by the hostd with this id.
    bindings:
      mqtt: {qos: 1, retain: false}
  hostdIdSendProgress:
    action: send
    channel: {$ref: '#/channels/hostdIdProgress'}
    summary: As hostdSendProgress, by the hostd with this id.
    bindings:
      mqtt: {qos: 1, retain: false}
  hostdIdSendJob:
    action: send
    channel: {$ref: '#/channels/hostdIdJob'}
    summary: As hostdSendJob, by the hostd with this id.
    bindings:
      mqtt: {qos: 1, retain: true}
  hostdIdSendStatus:
    action: send
    channel: {$ref: '#/channels/hostdIdStatus'}
    summary: As hostdSendStatus, by the hostd with this id.
    bindings:
      mqtt: {qos: 1, retain: true}
  publishStatus:
    action: send
    channel: {$ref: '#/channels/status'}
    summary: The rig announces itself online (retained, QoS 1); the broker publishes its will `offline`.
    bindings:
      mqtt: {qos: 1, retain: true}
  sendCommand:
    action: receive
    channel: {$ref: '#/channels/cmd'}
    summary: The rig receives one command from a host.
    bindings:
      mqtt: {qos: 1, retain: false}
    reply:
      channel: {$ref: '#/channels/ack'}
      messages:
        - $ref: '#/channels/ack/messages/ack'
  sendAck:
    action: send
    channel: {$ref: '#/channels/ack'}
    summary: The rig answers every command, malformed ones too (id null when it could not be read).
    bindings:
      mqtt: {qos: 0, retain: false}
  sendEvent:
    action: send
    channel: {$ref: '#/channels/event'}
    summary: The rig reports a completion (arrived, homed, stopped) or a latch (estop, fault), or its boot.
    bindings:
      mqtt: {qos: 0, retain: false}
  sendState:
    action: send
    channel: {$ref: '#/channels/state'}
    summary: The rig reports its mode, positions and targets.
    bindings:
      mqtt: {qos: 0, retain: true}

components:
  parameters:
    rig_id:
      description: The rig's id, 1-32 chars of [a-z0-9-].
    job_id:
      description: A hostd job id (UTC time and 4 hex digits, e.g. 20261213-154205-be9f).
    hostd_id:
      description: >-
        A hostd's id ([hostd] id), 1-32 chars of [a-z0-9-] as a rig id, and none of the job API's
        topic names (cmd, ack, progress, job, status).
  messages:
    status:
      name: status
      contentType: text/plain
      payload: {$ref: 'schemas/status.json'}
    cmd_ping:
      name: ping
      payload: {$ref: 'schemas/cmd-ping.json'}
      examples: [{"payload": {"id": "p1", "op": "ping"}}]
    cmd_home:
      name: home
      payload: {$ref: 'schemas/cmd-home.json'}
      examples: [{"payload": {"id": "h1", "op": "home"}}]
    cmd_move:
      name: move
      payload: {$ref: 'schemas/cmd-move.json'}
      examples: [{"payload": {"id": "m1", "op": "move", "arc": 10.0, "table": 20.0, "speed": 15}}]
    cmd_stop:
      name: stop
      payload: {$ref: 'schemas/cmd-stop.json'}
      examples: [{"payload": {"id": "s1", "op": "stop"}}]
    cmd_estop:
      name: estop
      payload: {$ref: 'schemas/cmd-estop.json'}
      examples: [{"payload": {"id": "e1", "op": "estop"}}]
    cmd_reset:
      name: reset
      payload: {$ref: 'schemas/cmd-reset.json'}
      examples: [{"payload": {"id": "r1", "op": "reset"}}]
    cmd_get_config:
      name: get_config
      payload: {$ref: 'schemas/cmd-get_config.json'}
      examples: [{"payload": {"id": "g1", "op": "get_config"}}]
    cmd_set_config:
      name: set_config
      payload: {$ref: 'schemas/cmd-set_config.json'}
      examples: [{"payload": {"id": "c1", "op": "set_config", "config": {"settle_time": 0.5}}}]
    ack:
      name: ack
      payload: {$ref: 'schemas/ack.json'}
      examples: [{"payload": {"id": "p1", "ok": true, "t_ms": 12345}}, {"payload": {"id": "m1", "ok": false, "err": "E_RANGE", "msg": "arc 200 outside [-95, 95]"}}, {"payload": {"id": null, "ok": false, "err": "E_PARSE", "msg": "invalid JSON"}}]
    event_arrived:
      name: arrived
      payload: {$ref: 'schemas/event-arrived.json'}
      examples: [{"payload": {"id": "m1", "ev": "arrived", "arc": 10.0, "table": 20.0, "t_ms": 12345}}]
    event_homed:
      name: homed
      payload: {$ref: 'schemas/event-homed.json'}
      examples: [{"payload": {"id": "h1", "ev": "homed", "arc": -95.0, "table": 0.0, "t_ms": 4000}}]
    event_stopped:
      name: stopped
      payload: {$ref: 'schemas/event-stopped.json'}
      examples: [{"payload": {"id": "m1", "ev": "stopped", "arc": 4.2, "table": 20.0, "t_ms": 5000, "reason": "superseded"}}]
    event_estop:
      name: estop
      payload: {$ref: 'schemas/event-estop.json'}
      examples: [{"payload": {"ev": "estop", "t_ms": 5100}}]
    event_fault:
      name: fault
      payload: {$ref: 'schemas/event-fault.json'}
      examples: [{"payload": {"ev": "fault", "code": "F_HOME_TIMEOUT", "msg": "endstop not reached in 30 s", "t_ms": 30500}}]
    event_boot:
      name: boot
      payload: {$ref: 'schemas/event-boot.json'}
      examples: [{"payload": {"ev": "boot", "fw": "1.0.0", "t_ms": 12}}]
    state:
      name: state
      payload: {$ref: 'schemas/state.json'}
      examples: [{"payload": {"seq": 7, "mode": "idle", "arc": 0.0, "table": 90.0, "arc_target": 0.0, "table_target": 90.0, "homed": true, "fw": "1.0.0", "uptime_ms": 5000, "rssi": -52}}]
    hostd_cmd_start:
      name: start
      payload: {$ref: 'schemas/hostd-cmd-start.json'}
      examples: [{"payload": {"id": "s1", "op": "start", "views": 96, "holdout": 8}}, {"payload": {"id": "s2", "op": "start", "views": 24, "train": {"model": "tinynerf", "minutes": 8, "set": {"n_samples": 32}}}}, {"payload": {"id": "s3", "op": "start", "plan": "grid", "train": false}}, {"payload": {"id": "s4", "op": "start", "views": 96, "holdout": 8, "mesh": {"format": "ply", "resolution": 256}}}]
    hostd_cmd_train:
      name: train
      payload: {$ref: 'schemas/hostd-cmd-train.json'}
      examples: [{"payload": {"id": "t1", "op": "train", "scan": "20261213-154205-be9f", "model": "fast", "minutes": 5, "export": false}}, {"payload": {"id": "t2", "op": "train", "scan": "20261213-154205-be9f", "mesh": true}}]
    hostd_cmd_pause:
      name: pause
      payload: {$ref: 'schemas/hostd-cmd-pause.json'}
      examples: [{"payload": {"id": "p1", "op": "pause", "job": "20261213-154205-be9f"}}]
    hostd_cmd_resume:
      name: resume
      payload: {$ref: 'schemas/hostd-cmd-resume.json'}
      examples: [{"payload": {"id": "r1", "op": "resume", "job": "20261213-154205-be9f"}}]
    hostd_cmd_cancel:
      name: cancel
      payload: {$ref: 'schemas/hostd-cmd-cancel.json'}
      examples: [{"payload": {"id": "c1", "op": "cancel", "job": "20261213-154205-be9f"}}]
    hostd_cmd_status:
      name: status
      payload: {$ref: 'schemas/hostd-cmd-status.json'}
      examples: [{"payload": {"id": "q1", "op": "status", "job": "20261213-154205-be9f"}}, {"payload": {"id": "q2", "op": "status"}}]
    hostd_cmd_list:
      name: list
      payload: {$ref: 'schemas/hostd-cmd-list.json'}
      examples: [{"payload": {"id": "l1", "op": "list", "limit": 20}}]
    hostd_ack:
      name: ack
      payload: {$ref: 'schemas/hostd-ack.json'}
      examples: [{"payload": {"id": "s1", "ok": true, "job": "20261213-154205-be9f", "total": 104, "holdout": 8, "estimate_s": 7.4, "scan_dir": "/data/scans/20261213-154205-be9f", "run_dir": "/data/runs/20261213-154205-be9f", "stages": ["capture", "train", "evaluate", "export"], "train": {"model": "fast", "minutes": 3, "downscale": 4, "set": {}, "evaluate": true, "export": true}}}, {"payload": {"id": "s2", "ok": false, "err": "E_FIELD", "msg": "train.model 'warp' is not a model; one of fast, tinynerf, nerf"}}]
    hostd_progress:
      name: progress
      payload: {$ref: 'schemas/hostd-progress.json'}
      examples: [{"payload": {"job": "20261213-154205-be9f", "stage": "capture", "phase": "capture", "state": "running", "done": 12, "total": 104, "index": 11, "eta_s": 6.1, "capture_s": 0.02}}, {"payload": {"job": "20261213-154205-be9f", "stage": "train", "phase": "train", "state": "running", "done": 42.5, "total": 180, "unit": "s", "step": 410, "eta_s": 137.5, "psnr": 27.4}}]
    hostd_job:
      name: job
      payload: {$ref: 'schemas/hostd-job.json'}
      examples: [{"payload": {"job": "20261213-154205-be9f", "kind": "scan", "state": "running", "request": {"views": 96, "holdout": 8, "train": {"model": "fast", "minutes": 3, "downscale": 4, "set": {}, "evaluate": true, "export": true}}, "scan_dir": "/data/scans/20261213-154205-be9f", "created": 1765640525.1, "updated": 1765640600.2, "error": null, "total": 104, "done": 104, "run_dir": "/data/runs/20261213-154205-be9f", "stages": [{"name": "capture", "state": "done", "started": 1765640525.2, "ended": 1765640533.0, "result": {"frames": 104, "scan_dir": "/data/scans/20261213-154205-be9f"}, "error": null}, {"name": "train", "state": "running", "started": 1765640533.1, "ended": null, "result": {"log": "/data/logs/20261213-154205-be9f/train.log", "resumed_from": 0, "step": 410}, "error": null}, {"name": "evaluate", "state": "pending", "started": null, "ended": null, "result": {}, "error": null}, {"name": "export", "state": "pending", "started": null, "ended": null, "result": {}, "error": null}], "train_psnr": null, "psnr": null, "ssim": null, "onnx": null, "mesh": null}}]
