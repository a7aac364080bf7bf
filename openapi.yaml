openapi: 3.1.0
info:
  title: HyNN-Locate
  summary: Indoor robot localisation from Massive-MIMO CSI, with per-robot Kalman filtering.
  description: 'Besides these HTTP routes, `GET /stream` upgrades to a WebSocket: one robot session''s
    binary frames in, the answers of /locate out in order. OpenAPI cannot describe it: its protocol is
    in docs/api.md, section ''The /stream WebSocket''.'
  version: 0.1.0
paths:
  /sessions:
    post:
      summary: Create Session
      description: 'Start a robot session: which model, how to filter, optionally where it starts.'
      operationId: create_session_sessions_post
      security:
      - {}
      - APIKeyHeader: []
      parameters:
      - name: Idempotency-Key
        in: header
        required: false
        schema:
          anyOf:
          - type: string
            minLength: 1
            maxLength: 255
          - type: 'null'
          description: 'A client''s name for this creation (a UUID): the same key with the same body within
            the session idle time answers 201 with the session it created (and `Idempotent-Replayed: true`)
            instead of a second session; with another body, 422.'
          title: Idempotency-Key
        description: 'A client''s name for this creation (a UUID): the same key with the same body within
          the session idle time answers 201 with the session it created (and `Idempotent-Replayed: true`)
          instead of a second session; with another body, 422.'
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/SessionCreate'
      responses:
        '201':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/SessionInfo'
        '401':
          description: Missing or wrong API key (a server started with API keys).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: The session belongs to another API key.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: 'Unknown session, model or version; POST /sessions: no model for the array and
            antennas.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Out-of-order frame, a different frame at the timestamp of one already applied,
            odometry before any position, several models fit the request (name one), or the session's
            model version is no longer served (reset the session).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Body over the limit.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unsupported Content-Type.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'Invalid request: the message says what to fix.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: 'This API key is over one of its limits (frames per second, session creations per
            second, live sessions under the ''refuse'' policy): retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'Models still loading, the server at a limit of its own (sessions, queued frames)
            or the session store unavailable: retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '400':
          description: The body is not JSON.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
  /sessions/{session_id}:
    get:
      summary: Get Session
      operationId: get_session_sessions__session_id__get
      security:
      - {}
      - APIKeyHeader: []
      parameters:
      - name: session_id
        in: path
        required: true
        schema:
          type: string
          title: Session Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/SessionInfo'
        '401':
          description: Missing or wrong API key (a server started with API keys).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: The session belongs to another API key.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: 'Unknown session, model or version; POST /sessions: no model for the array and
            antennas.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Out-of-order frame, a different frame at the timestamp of one already applied,
            odometry before any position, several models fit the request (name one), or the session's
            model version is no longer served (reset the session).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Body over the limit.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unsupported Content-Type.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'Invalid request: the message says what to fix.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: 'This API key is over one of its limits (frames per second, session creations per
            second, live sessions under the ''refuse'' policy): retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'Models still loading, the server at a limit of its own (sessions, queued frames)
            or the session store unavailable: retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
    delete:
      summary: Delete Session
      operationId: delete_session_sessions__session_id__delete
      security:
      - {}
      - APIKeyHeader: []
      parameters:
      - name: session_id
        in: path
        required: true
        schema:
          type: string
          title: Session Id
      responses:
        '204':
          description: Successful Response
        '401':
          description: Missing or wrong API key (a server started with API keys).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: The session belongs to another API key.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: 'Unknown session, model or version; POST /sessions: no model for the array and
            antennas.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Out-of-order frame, a different frame at the timestamp of one already applied,
            odometry before any position, several models fit the request (name one), or the session's
            model version is no longer served (reset the session).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Body over the limit.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unsupported Content-Type.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'Invalid request: the message says what to fix.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: 'This API key is over one of its limits (frames per second, session creations per
            second, live sessions under the ''refuse'' policy): retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'Models still loading, the server at a limit of its own (sessions, queued frames)
            or the session store unavailable: retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
  /sessions/{session_id}/reset:
    post:
      summary: Reset Session
      description: 'Re-initialise the filter at a pose, or at the next frame (like robot_localization''s

        set_pose). The session keeps its model''s version unless the body names a model; a session

        whose version is no longer served moves to its model''s current one.'
      operationId: reset_session_sessions__session_id__reset_post
      security:
      - {}
      - APIKeyHeader: []
      parameters:
      - name: session_id
        in: path
        required: true
        schema:
          type: string
          title: Session Id
      requestBody:
        content:
          application/json:
            schema:
              anyOf:
              - $ref: '#/components/schemas/SessionReset'
              - type: 'null'
              title: Body
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/SessionInfo'
        '401':
          description: Missing or wrong API key (a server started with API keys).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: The session belongs to another API key.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: 'Unknown session, model or version; POST /sessions: no model for the array and
            antennas.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Out-of-order frame, a different frame at the timestamp of one already applied,
            odometry before any position, several models fit the request (name one), or the session's
            model version is no longer served (reset the session).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Body over the limit.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unsupported Content-Type.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'Invalid request: the message says what to fix.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: 'This API key is over one of its limits (frames per second, session creations per
            second, live sessions under the ''refuse'' policy): retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'Models still loading, the server at a limit of its own (sessions, queued frames)
            or the session store unavailable: retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '400':
          description: The body is not JSON.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
  /sessions/{session_id}/odometry:
    post:
      summary: Session Odometry
      description: 'An odometry-only update between CSI frames: the twist of nav_msgs/Odometry (v, omega

        and their variances) at ``timestamp``, on the frames'' clock. The filter predicts to it and

        applies the odometry (a robot''s first one switches its session to the unicycle model).'
      operationId: session_odometry_sessions__session_id__odometry_post
      security:
      - {}
      - APIKeyHeader: []
      parameters:
      - name: session_id
        in: path
        required: true
        schema:
          type: string
          title: Session Id
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/OdometryUpdate'
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/OdometryResult'
        '401':
          description: Missing or wrong API key (a server started with API keys).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: The session belongs to another API key.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: 'Unknown session, model or version; POST /sessions: no model for the array and
            antennas.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Out-of-order frame, a different frame at the timestamp of one already applied,
            odometry before any position, several models fit the request (name one), or the session's
            model version is no longer served (reset the session).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Body over the limit.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unsupported Content-Type.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'Invalid request: the message says what to fix.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: 'This API key is over one of its limits (frames per second, session creations per
            second, live sessions under the ''refuse'' policy): retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'Models still loading, the server at a limit of its own (sessions, queued frames)
            or the session store unavailable: retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '400':
          description: The body is not JSON.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
  /locate:
    post:
      summary: Locate
      description: 'Locate one frame. JSON or msgpack body (see LocateRequest), or raw little-endian float32

        features with ``session_id``, ``model``, ``array``, ``timestamp`` and ``layout`` in the

        query, and the robot''s odometry as ``odom_v``, ``odom_omega``, ``odom_v_var`` and

        ``odom_omega_var`` (all four or none).'
      operationId: locate_locate_post
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/LocateRequest'
          application/msgpack:
            schema:
              $ref: '#/components/schemas/LocateRequest'
          application/octet-stream:
            schema:
              type: string
              maxLength: 51200
              minLength: 800
              format: binary
              description: Little-endian float32 features, a multiple of 800 bytes (A * 200 values in
                the order of csi.features); metadata in the query.
        required: true
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/LocateResponse'
        '401':
          description: Missing or wrong API key (a server started with API keys).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: The session belongs to another API key.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: 'Unknown session, model or version; POST /sessions: no model for the array and
            antennas.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Out-of-order frame, a different frame at the timestamp of one already applied,
            odometry before any position, several models fit the request (name one), or the session's
            model version is no longer served (reset the session).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Body over the limit.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unsupported Content-Type.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'Invalid request: the message says what to fix.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: 'This API key is over one of its limits (frames per second, session creations per
            second, live sessions under the ''refuse'' policy): retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'Models still loading, the server at a limit of its own (sessions, queued frames)
            or the session store unavailable: retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - APIKeyHeader: []
  /locate/batch:
    post:
      summary: Locate Batch
      description: 'Locate many frames at once: stateless, or one session''s frames in timestamp order.

        Raw float32 bodies hold the frames back to back, with ``?timestamps=t1,t2,...``.'
      operationId: locate_batch_locate_batch_post
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/LocateBatchRequest'
          application/msgpack:
            schema:
              $ref: '#/components/schemas/LocateBatchRequest'
          application/octet-stream:
            schema:
              type: string
              minLength: 800
              format: binary
              description: Frames of little-endian float32 features back to back, as many as ?timestamps=
                lists, each A * 800 bytes.
        required: true
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/LocateBatchResponse'
        '401':
          description: Missing or wrong API key (a server started with API keys).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: The session belongs to another API key.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: 'Unknown session, model or version; POST /sessions: no model for the array and
            antennas.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Out-of-order frame, a different frame at the timestamp of one already applied,
            odometry before any position, several models fit the request (name one), or the session's
            model version is no longer served (reset the session).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Body over the limit.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unsupported Content-Type.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'Invalid request: the message says what to fix.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: 'This API key is over one of its limits (frames per second, session creations per
            second, live sessions under the ''refuse'' policy): retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'Models still loading, the server at a limit of its own (sessions, queued frames)
            or the session store unavailable: retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - APIKeyHeader: []
  /models:
    get:
      summary: List Models
      description: 'Every loaded version of every bundle with its manifest figures (validation covariance,

        test metrics), and whether it is the version its model id names (``current``).'
      operationId: list_models_models_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                items:
                  $ref: '#/components/schemas/ModelInfo'
                type: array
                title: Response List Models Models Get
        '401':
          description: Missing or wrong API key (a server started with API keys).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: The session belongs to another API key.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: 'Unknown session, model or version; POST /sessions: no model for the array and
            antennas.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Out-of-order frame, a different frame at the timestamp of one already applied,
            odometry before any position, several models fit the request (name one), or the session's
            model version is no longer served (reset the session).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Body over the limit.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unsupported Content-Type.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'Invalid request: the message says what to fix.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: 'This API key is over one of its limits (frames per second, session creations per
            second, live sessions under the ''refuse'' policy): retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'Models still loading, the server at a limit of its own (sessions, queued frames)
            or the session store unavailable: retry after Retry-After.'
          headers:
            Retry-After:
              description: Whole seconds to wait before trying again (at least 1).
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - APIKeyHeader: []
  /healthz:
    get:
      summary: Healthz
      description: 'Liveness: the process answers.'
      operationId: healthz_healthz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                additionalProperties:
                  type: string
                type: object
                title: Response Healthz Healthz Get
  /readyz:
    get:
      summary: Readyz
      description: 'Readiness: every bundle loaded and warmed up. The session store''s state is in the
        body

        (``session_store``: ``ok`` or ``unavailable``) but does not make it 503: stateless /locate

        still serves while the store is down, and session routes answer 503 themselves.'
      operationId: readyz_readyz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
        '503':
          description: Not ready yet.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
  /metrics:
    get:
      summary: Metrics
      description: 'Prometheus exposition (in a replica of several workers, all of them: its sums); an

        unreachable store is counted (its alert), never a failed scrape.'
      operationId: metrics_metrics_get
      responses:
        '200':
          description: Successful Response
  /admin/models/reload:
    post:
      summary: Reload Models
      description: 'Rescan the models folder and serve its new or changed bundles without a restart, each

        verified first (checksums, a probe frame through each graph) and then made current in one

        step; sessions keep the version they started with.'
      operationId: reload_models_admin_models_reload_post
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ReloadAnswer'
        '401':
          description: No admin key, or a wrong one.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'The server has no admin keys: the route is off.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'A bundle failed (its checksums, its probe frame, a second bundle of its model
            id): it changed nothing; the others were applied. Or a worker of the replica could not serve
            what the reload made current: it is not ready.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ReloadAnswer'
      security:
      - {}
      - APIKeyHeader: []
  /ui:
    get:
      summary: The live map (an HTML page)
      description: 'The dataset''s area and every active session of the caller (raw fixes, filtered track,

        covariance ellipse, rejected fixes, re-localisations) with a table of model, frames, rate

        and latency, and each model''s health (``GET /models``: its live calibration beside its

        test figures), updating live. The page asks for the API key when the server wants one.'
      operationId: ui_ui_get
      responses:
        '200':
          description: Successful Response
          content:
            text/html:
              schema:
                type: string
  /live:
    get:
      summary: The live map's feed (Server-Sent Events)
      description: "Server-Sent Events of the caller's sessions. The server reads the session store\n\
        once per key for all of that key's feeds (so every worker's and replica's frames show), at the\n\
        shortest `interval` its feeds asked for, and sends a feed at most one event per its `interval`:\n\
        \n* `map` once: `squares` (the dataset's four squares, `[x0, y0, x1, y1]` m), `models` (per model:\n\
        \  array, antenna count, antenna positions `[[x, y], ...]` m), the names of a trail row's\n  fields\
        \ (`trail_fields`) and flag bits (`trail_flags`), and this feed's `interval`, `limit`\n  and `lifetime_s`\
        \ as the server bounded them;\n* `update` when something changed, and always once first: `sessions`\
        \ (per session with new\n  results: model, counters, area, `rows`: the new trail rows, `skipped`:\
        \ frames that left the\n  trail before this feed saw them; the first update has every live session)\
        \ and `ended`\n  (session ids gone since the last update);\n* `error` when the session store is\
        \ unreachable (the feed keeps polling);\n* `end` when the feed has lasted the server's `HYNN_LIVE_MAX_LIFETIME_S`:\
        \ the stream closes,\n  reconnect (the new feed sends every session's trail again).\n\nThe server\
        \ bounds every feed: an `interval` under its `HYNN_LIVE_MIN_INTERVAL_S` is raised to\nit, a `limit`\
        \ over its `HYNN_LIVE_MAX_LIMIT` is lowered to it, and a key may hold\n`HYNN_MAX_FEEDS_PER_KEY`\
        \ open feeds (then 429), the server `HYNN_MAX_FEEDS` (then 503), both\nwith `Retry-After`.\n\n\
        A key sees only its own sessions; a server without keys shows every session. Send the key in\n\
        the `X-API-Key` header (read the stream with `fetch()`: `EventSource` cannot send headers)."
      operationId: live_live_get
      security:
      - {}
      - APIKeyHeader: []
      parameters:
      - name: interval
        in: query
        required: false
        schema:
          type: number
          maximum: 10.0
          minimum: 0.05
          description: Seconds between two polls of the store, so at least between two events (raised
            to the server's minimum).
          default: 0.25
          title: Interval
        description: Seconds between two polls of the store, so at least between two events (raised to
          the server's minimum).
      - name: limit
        in: query
        required: false
        schema:
          type: integer
          maximum: 500
          minimum: 1
          description: At most this many sessions, latest first (lowered to the server's maximum).
          default: 50
          title: Limit
        description: At most this many sessions, latest first (lowered to the server's maximum).
      responses:
        '200':
          description: A stream of events, until the feed's lifetime ends.
          content:
            text/event-stream:
              schema:
                type: string
        '401':
          description: Missing or wrong API key.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'Invalid query: the message says what to fix.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: 'This key has its most open feeds: close one (see `Retry-After`).'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'The server has its most open feeds: retry after `Retry-After`.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
components:
  schemas:
    AreaSpec:
      properties:
        box:
          anyOf:
          - prefixItems:
            - type: number
              maximum: 10000.0
              minimum: -10000.0
            - type: number
              maximum: 10000.0
              minimum: -10000.0
            - type: number
              maximum: 10000.0
              minimum: -10000.0
            - type: number
              maximum: 10000.0
              minimum: -10000.0
            type: array
            maxItems: 4
            minItems: 4
          - type: 'null'
          title: Box
          description: '[x_min, y_min, x_max, y_max], m, |value| <= 10000.'
        polygon:
          anyOf:
          - items:
              prefixItems:
              - type: number
                maximum: 10000.0
                minimum: -10000.0
              - type: number
                maximum: 10000.0
                minimum: -10000.0
              type: array
              maxItems: 2
              minItems: 2
            type: array
            maxItems: 64
            minItems: 3
          - type: 'null'
          title: Polygon
          description: Vertices [[x, y], ...] in order (either orientation), m, |value| <= 10000; at most
            64, none repeated, the edges not crossing.
      additionalProperties: false
      type: object
      title: AreaSpec
      description: 'Where the robot can be: a box (``x_min < x_max``, ``y_min < y_max``) or a simple polygon

        (its vertices enclose a surface, none repeated, no two edges crossing or touching but at

        their shared corner), m; filtered positions stay inside.'
    BundleReload:
      properties:
        bundle:
          type: string
          title: Bundle
          description: The folder's name.
        model_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Model Id
          description: 'Its model id (null: its manifest is unreadable).'
        version:
          anyOf:
          - type: string
          - type: 'null'
          title: Version
        outcome:
          type: string
          enum:
          - loaded
          - current
          - unchanged
          - failed
          title: Outcome
          description: '''loaded'': verified and now current; ''current'': a version still loaded made
            current again (a rollback); ''unchanged'': already current; ''failed'': refused, nothing changed
            for it (see detail).'
        detail:
          anyOf:
          - type: string
          - type: 'null'
          title: Detail
          description: Why it failed.
      type: object
      required:
      - bundle
      - model_id
      - version
      - outcome
      title: BundleReload
      description: What a reload did with one bundle folder of the models folder.
    DriftLimits:
      properties:
        expected_mean_nis:
          type: number
          title: Expected Mean Nis
          description: A calibrated model's mean NIS (2).
        expected_inside_95:
          type: number
          title: Expected Inside 95
          description: A calibrated model's share inside (0.95).
        mean_nis_range:
          prefixItems:
          - type: number
          - type: number
          type: array
          maxItems: 2
          minItems: 2
          title: Mean Nis Range
          description: A mean NIS outside drifts.
        min_inside_95:
          type: number
          title: Min Inside 95
          description: A share inside under this drifts.
        min_fixes:
          type: integer
          title: Min Fixes
          description: Fewer fixes in the window tell nothing yet.
      type: object
      required:
      - expected_mean_nis
      - expected_inside_95
      - mean_nis_range
      - min_inside_95
      - min_fixes
      title: DriftLimits
      description: 'What a model''s window is judged by: the same figures as the NIS-drift alert''s.'
    FilteredState:
      properties:
        x:
          type: number
          title: X
        y:
          type: number
          title: Y
        vx:
          type: number
          title: Vx
        vy:
          type: number
          title: Vy
        heading:
          anyOf:
          - type: number
          - type: 'null'
          title: Heading
          description: rad, once the session has odometry (the unicycle model).
        wheel_scale:
          anyOf:
          - type: number
          - type: 'null'
          title: Wheel Scale
          description: 'Once the session has odometry: the filter''s estimate of the true wheel radius
            over the one the odometry assumes (1.02: the robot covers 2 % more than its odometry says),
            learnt from the CSI fixes.'
        cloud:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          title: Cloud
          description: '''mcl'' sessions: 64 points [[x, y], ...] (m) drawn from the particle cloud by
            weight, for a map.'
      type: object
      required:
      - x
      - y
      - vx
      - vy
      title: FilteredState
    KalmanOptions:
      properties:
        enabled:
          type: boolean
          title: Enabled
          description: 'Filter the estimates (false: raw estimates only).'
          default: true
        mode:
          type: string
          enum:
          - tuned
          - paper
          - mcl
          - adaptive
          title: Mode
          description: '''tuned'' (gated), ''paper'' (the paper''s), ''adaptive'' (tuned with its fix
            scale and process noise estimated from the session''s innovations) or ''mcl'' (a particle
            filter: Monte Carlo localisation; gate_chi2, reinit_after and jump_chi2 do not apply).'
          default: tuned
        process_noise:
          type: number
          maximum: 1000000.0
          exclusiveMinimum: 0.0
          title: Process Noise
          description: White-noise acceleration variance, (m/s^2)^2.
          default: 0.005
        gate_chi2:
          type: number
          maximum: 1000000000.0
          exclusiveMinimum: 0.0
          title: Gate Chi2
          description: 'Mahalanobis gate, chi-square with 2 dof (99 %: 9.21).'
          default: 9.21
        reinit_after:
          type: integer
          maximum: 1000.0
          minimum: 1.0
          title: Reinit After
          description: Re-localise when this many consecutive fixes are rejected and agree with each other,
            away from the track (a kidnapping); scattered outliers never do.
          default: 2
        jump_chi2:
          type: number
          maximum: 1000000000000.0
          exclusiveMinimum: 0.0
          title: Jump Chi2
          description: 'Re-localise at a single rejected fix this far from the track (squared Mahalanobis
            distance, chi-square with 2 dof), when it also jumped away from the fixes before it; 1e12:
            never.'
          default: 200.0
        initial_speed_std:
          type: number
          maximum: 1000.0
          exclusiveMinimum: 0.0
          title: Initial Speed Std
          description: Velocity std at a (re)start, m/s.
          default: 1.0
        max_gap_s:
          type: number
          maximum: 1000000000.0
          exclusiveMinimum: 0.0
          title: Max Gap S
          description: Restart after a silence longer than this, s.
          default: 60.0
      additionalProperties: false
      type: object
      title: KalmanOptions
    LiveCalibration:
      properties:
        fixes:
          type: integer
          title: Fixes
          description: Accepted fixes in the window (at most 1,000).
        mean_nis:
          type: number
          title: Mean Nis
          description: 'Their mean NIS: about 2 while the stated errors hold.'
        inside_95:
          type: number
          title: Inside 95
          description: 'The share of their NIS within the 95 % quantile: 0.95 then.'
        verdict:
          type: string
          enum:
          - fits
          - drifting
          - too_few_fixes
          title: Verdict
          description: 'drifting: the mean NIS outside `limits.mean_nis_range` or the share inside under
            `limits.min_inside_95`; too_few_fixes under 50.'
        limits:
          $ref: '#/components/schemas/DriftLimits'
      type: object
      required:
      - fixes
      - mean_nis
      - inside_95
      - verdict
      - limits
      title: LiveCalibration
      description: 'This model version''s latest accepted fixes as the tuned filter saw them, each worker''s

        window pooled over the replica''s workers.'
    LocateBatchResponse:
      properties:
        model_id:
          type: string
          title: Model Id
        model_version:
          type: string
          title: Model Version
          description: The version that located the frames.
        session_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Session Id
        results:
          items:
            $ref: '#/components/schemas/LocateResult'
          type: array
          title: Results
        latency_ms:
          type: number
          title: Latency Ms
      type: object
      required:
      - model_id
      - model_version
      - session_id
      - results
      - latency_ms
      title: LocateBatchResponse
    LocateResponse:
      properties:
        timestamp:
          type: number
          title: Timestamp
        raw:
          $ref: '#/components/schemas/Position'
          description: The HyNN estimate, m.
        raw_std:
          anyOf:
          - $ref: '#/components/schemas/Position'
          - type: 'null'
          description: The estimate's per-axis standard deviation, m, from the bundle's own calibrated
            uncertainty output (null for bundles without one); with raw_corr, the filter's R.
        raw_corr:
          anyOf:
          - type: number
          - type: 'null'
          title: Raw Corr
          description: 'The correlation of the estimate''s x and y errors, in (-1, 1), from the bundle''s
            graph (null for bundles without it: then the errors are taken as uncorrelated). An array places
            a source by its angle far better than by its range, so the errors lie along the line to the
            array.'
        filtered:
          anyOf:
          - $ref: '#/components/schemas/FilteredState'
          - type: 'null'
          description: Kalman state (sessions with a filter).
        covariance:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          title: Covariance
          description: 2 x 2 position covariance, m^2.
        accepted:
          anyOf:
          - type: boolean
          - type: 'null'
          title: Accepted
          description: Did the gate accept the measurement?
        reinitialised:
          type: boolean
          title: Reinitialised
          default: false
        reverted:
          type: boolean
          title: Reverted
          description: 'The filter went back to the track its latest re-localisation left: the fixes since
            showed that the ones it re-localised at had erred alike, not that the robot was moved (sessions
            with odometry). The position jumps, as at a re-localisation.'
          default: false
        mahalanobis2:
          anyOf:
          - type: number
          - type: 'null'
          title: Mahalanobis2
        fixes_outside:
          anyOf:
          - type: number
          - type: 'null'
          title: Fixes Outside
          description: 'The tuned filter: the share of the session''s fixes outside their stated 95 %
            ellipse around the truth, estimated from how far its latest ones (up to 12) erred from the
            track; 0.05 while the bundle''s stated errors hold. Null before 6 fixes.'
        misfit:
          anyOf:
          - type: boolean
          - type: 'null'
          title: Misfit
          description: 'More than half of those fixes fell outside their ellipses: the bundle''s stated
            errors do not hold on these frames (another site, or CSI unlike its training), so its positions
            may be far off while stating centimetres; the filter weighs the fixes by how far they err
            rather than by what they state. Null before 6 fixes.'
        model_id:
          type: string
          title: Model Id
        model_version:
          type: string
          title: Model Version
          description: The version that located the frame.
        session_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Session Id
        latency_ms:
          type: number
          title: Latency Ms
          description: Server-side time for this request.
      type: object
      required:
      - timestamp
      - raw
      - filtered
      - covariance
      - accepted
      - model_id
      - model_version
      - session_id
      - latency_ms
      title: LocateResponse
    LocateResult:
      properties:
        timestamp:
          type: number
          title: Timestamp
        raw:
          $ref: '#/components/schemas/Position'
          description: The HyNN estimate, m.
        raw_std:
          anyOf:
          - $ref: '#/components/schemas/Position'
          - type: 'null'
          description: The estimate's per-axis standard deviation, m, from the bundle's own calibrated
            uncertainty output (null for bundles without one); with raw_corr, the filter's R.
        raw_corr:
          anyOf:
          - type: number
          - type: 'null'
          title: Raw Corr
          description: 'The correlation of the estimate''s x and y errors, in (-1, 1), from the bundle''s
            graph (null for bundles without it: then the errors are taken as uncorrelated). An array places
            a source by its angle far better than by its range, so the errors lie along the line to the
            array.'
        filtered:
          anyOf:
          - $ref: '#/components/schemas/FilteredState'
          - type: 'null'
          description: Kalman state (sessions with a filter).
        covariance:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          title: Covariance
          description: 2 x 2 position covariance, m^2.
        accepted:
          anyOf:
          - type: boolean
          - type: 'null'
          title: Accepted
          description: Did the gate accept the measurement?
        reinitialised:
          type: boolean
          title: Reinitialised
          default: false
        reverted:
          type: boolean
          title: Reverted
          description: 'The filter went back to the track its latest re-localisation left: the fixes since
            showed that the ones it re-localised at had erred alike, not that the robot was moved (sessions
            with odometry). The position jumps, as at a re-localisation.'
          default: false
        mahalanobis2:
          anyOf:
          - type: number
          - type: 'null'
          title: Mahalanobis2
        fixes_outside:
          anyOf:
          - type: number
          - type: 'null'
          title: Fixes Outside
          description: 'The tuned filter: the share of the session''s fixes outside their stated 95 %
            ellipse around the truth, estimated from how far its latest ones (up to 12) erred from the
            track; 0.05 while the bundle''s stated errors hold. Null before 6 fixes.'
        misfit:
          anyOf:
          - type: boolean
          - type: 'null'
          title: Misfit
          description: 'More than half of those fixes fell outside their ellipses: the bundle''s stated
            errors do not hold on these frames (another site, or CSI unlike its training), so its positions
            may be far off while stating centimetres; the filter weighs the fixes by how far they err
            rather than by what they state. Null before 6 fixes.'
      type: object
      required:
      - timestamp
      - raw
      - filtered
      - covariance
      - accepted
      title: LocateResult
    ModelInfo:
      properties:
        model_id:
          type: string
          title: Model Id
        version:
          type: string
          title: Version
          description: The manifest's declared version, else the first 12 hex digits of the sha256 of
            its manifest.json; name it as 'model_id@version'.
        current:
          type: boolean
          title: Current
          description: Is this the version the model id names?
        array:
          type: string
          title: Array
        n_antennas:
          type: integer
          title: N Antennas
        feature_layout:
          type: string
          title: Feature Layout
        variant:
          type: string
          title: Variant
        variants:
          items:
            type: string
          type: array
          title: Variants
        validation_error_covariance_mm2:
          items:
            items:
              type: number
            type: array
          type: array
          title: Validation Error Covariance Mm2
        test_metrics:
          additionalProperties: true
          type: object
          title: Test Metrics
        training:
          additionalProperties: true
          type: object
          title: Training
        live_calibration:
          anyOf:
          - $ref: '#/components/schemas/LiveCalibration'
          - type: 'null'
          description: How this version's latest fixes fitted what it states, over the replica's workers,
            to compare with its test figures (null before the tuned filter accepted any).
      type: object
      required:
      - model_id
      - version
      - current
      - array
      - n_antennas
      - feature_layout
      - variant
      - variants
      - validation_error_covariance_mm2
      - test_metrics
      - training
      title: ModelInfo
    OdometryResult:
      properties:
        timestamp:
          type: number
          title: Timestamp
        filtered:
          anyOf:
          - $ref: '#/components/schemas/FilteredState'
          - type: 'null'
          description: Kalman state (sessions with a filter).
        covariance:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          title: Covariance
          description: 2 x 2 position covariance, m^2.
      type: object
      required:
      - timestamp
      - filtered
      - covariance
      title: OdometryResult
    OdometryUpdate:
      properties:
        v:
          type: number
          maximum: 10.0
          minimum: -10.0
          title: V
          description: Forward speed, m/s.
        omega:
          type: number
          maximum: 100.0
          minimum: -100.0
          title: Omega
          description: Turn rate, rad/s, counter-clockwise.
        v_var:
          type: number
          maximum: 1000000.0
          minimum: 1.0e-12
          title: V Var
          description: Variance of v, (m/s)^2, at least 1e-12.
        omega_var:
          type: number
          maximum: 1000000.0
          minimum: 1.0e-12
          title: Omega Var
          description: Variance of omega, (rad/s)^2, at least 1e-12.
        timestamp:
          type: number
          maximum: 10000000000.0
          minimum: 0.0
          title: Timestamp
          description: Time of the twist, s, in [0, 10,000,000,000] (the frames' clock).
      additionalProperties: false
      type: object
      required:
      - v
      - omega
      - v_var
      - omega_var
      - timestamp
      title: OdometryUpdate
      description: 'An odometry-only update of a session, between CSI frames (robots publish odometry
        at

        10-50 Hz and CSI at a few Hz).'
    Pose:
      properties:
        x:
          type: number
          maximum: 10000.0
          minimum: -10000.0
          title: X
          description: m, |value| <= 10000
        y:
          type: number
          maximum: 10000.0
          minimum: -10000.0
          title: Y
          description: m, |value| <= 10000
        vx:
          anyOf:
          - type: number
            maximum: 100.0
            minimum: -100.0
          - type: 'null'
          title: Vx
          description: m/s, |value| <= 100 (with vy)
        vy:
          anyOf:
          - type: number
            maximum: 100.0
            minimum: -100.0
          - type: 'null'
          title: Vy
          description: m/s, |value| <= 100 (with vx)
        yaw:
          anyOf:
          - type: number
            maximum: 10.0
            minimum: -10.0
          - type: 'null'
          title: Yaw
          description: Heading, rad counter-clockwise from +x (for a robot that sends odometry).
      additionalProperties: false
      type: object
      required:
      - x
      - y
      title: Pose
    Position:
      properties:
        x:
          type: number
          title: X
        y:
          type: number
          title: Y
      type: object
      required:
      - x
      - y
      title: Position
    Problem:
      properties:
        detail:
          type: string
          title: Detail
      type: object
      required:
      - detail
      title: Problem
      description: 'Every error: what is wrong and what to fix.'
    ReloadAnswer:
      properties:
        detail:
          type: string
          title: Detail
          description: 'A summary (on a 422: what failed).'
        bundles:
          items:
            $ref: '#/components/schemas/BundleReload'
          type: array
          title: Bundles
          description: What the worker answering did.
        current:
          items:
            type: string
          type: array
          title: Current
          description: Each model's current 'id@version', afterwards.
        generation:
          anyOf:
          - type: integer
          - type: 'null'
          title: Generation
          description: 'The replica''s reload generation this reload made, which its other workers follow
            (null: a server of one worker).'
        workers:
          items:
            $ref: '#/components/schemas/WorkerState'
          type: array
          title: Workers
          description: 'Every live worker of the replica once it followed the reload, or as it was after
            20 s (empty: a server of one worker).'
      type: object
      required:
      - detail
      - bundles
      - current
      title: ReloadAnswer
    SessionCreate:
      properties:
        model:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          title: Model
          description: A model id (its current version) or 'id@version' (that version, while it is loaded;
            see GET /models). The session keeps the version it starts with.
        array:
          anyOf:
          - type: string
            enum:
            - ULA
            - URA
            - DIS
          - type: 'null'
          title: Array
          description: Array configuration.
        n_antennas:
          anyOf:
          - type: integer
            maximum: 64.0
            minimum: 1.0
          - type: 'null'
          title: N Antennas
          description: Antennas the robot sends.
        kalman:
          $ref: '#/components/schemas/KalmanOptions'
        initial_pose:
          anyOf:
          - $ref: '#/components/schemas/Pose'
          - type: 'null'
          description: Start pose, taken as exact.
        area:
          anyOf:
          - $ref: '#/components/schemas/AreaSpec'
          - type: 'null'
          description: The area the robot moves in; filtered positions stay inside.
      additionalProperties: false
      type: object
      title: SessionCreate
    SessionInfo:
      properties:
        session_id:
          type: string
          title: Session Id
        model_id:
          type: string
          title: Model Id
        model_version:
          anyOf:
          - type: string
          - type: 'null'
          title: Model Version
          description: 'The version the session is pinned to (null: a session stored before versions,
            served by the current one and pinned at its next frame).'
        n_antennas:
          type: integer
          title: N Antennas
        kalman:
          $ref: '#/components/schemas/KalmanOptions'
        created_at:
          type: number
          title: Created At
          description: Unix time, s.
        last_timestamp:
          anyOf:
          - type: number
          - type: 'null'
          title: Last Timestamp
          description: Timestamp of the last frame, s.
        frames:
          type: integer
          title: Frames
        accepted:
          type: integer
          title: Accepted
        rejected:
          type: integer
          title: Rejected
        state:
          anyOf:
          - $ref: '#/components/schemas/FilteredState'
          - type: 'null'
        covariance:
          anyOf:
          - items:
              items:
                type: number
              type: array
            type: array
          - type: 'null'
          title: Covariance
          description: 2 x 2 position covariance, m^2.
        fixes_outside:
          anyOf:
          - type: number
          - type: 'null'
          title: Fixes Outside
          description: The share of the latest fixes outside their stated 95 % ellipse, as in the frames'
            answers (null before 6 fixes, and without the tuned filter).
        misfit:
          anyOf:
          - type: boolean
          - type: 'null'
          title: Misfit
          description: 'More than half of them: the bundle does not fit the frames.'
      type: object
      required:
      - session_id
      - model_id
      - model_version
      - n_antennas
      - kalman
      - created_at
      - last_timestamp
      - frames
      - accepted
      - rejected
      - state
      - covariance
      title: SessionInfo
    SessionReset:
      properties:
        pose:
          anyOf:
          - $ref: '#/components/schemas/Pose'
          - type: 'null'
          description: 'Re-initialise here; none: at the next frame.'
        model:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          title: Model
          description: 'A model id (its current version) or ''id@version'' (that version, while it is
            loaded; see GET /models). Move the session to it; none: the session keeps its version, or
            moves to its model''s current one when its version is no longer served.'
      additionalProperties: false
      type: object
      title: SessionReset
    WorkerState:
      properties:
        pid:
          type: integer
          title: Pid
        generation:
          type: integer
          title: Generation
          description: The replica's latest reload it has followed.
        current:
          items:
            type: string
          type: array
          title: Current
          description: Each model's current 'id@version' in it.
        ready:
          type: boolean
          title: Ready
        detail:
          anyOf:
          - type: string
          - type: 'null'
          title: Detail
          description: Why it is not ready.
      type: object
      required:
      - pid
      - generation
      - current
      - ready
      title: WorkerState
      description: One uvicorn worker of the replica after the reload.
    CartesianCsi:
      additionalProperties: false
      description: One frame's CSI as real and imaginary parts, each [A][100].
      properties:
        real:
          items:
            items:
              maximum: 3.4028234663852886e+38
              minimum: -3.4028234663852886e+38
              type: number
            maxItems: 100
            minItems: 100
            type: array
          maxItems: 64
          minItems: 1
          title: Real
          type: array
        imag:
          items:
            items:
              maximum: 3.4028234663852886e+38
              minimum: -3.4028234663852886e+38
              type: number
            maxItems: 100
            minItems: 100
            type: array
          maxItems: 64
          minItems: 1
          title: Imag
          type: array
      required:
      - real
      - imag
      title: CartesianCsi
      type: object
    LocateBatchRequest:
      additionalProperties: false
      description: 'Many frames: stateless, or one session''s frames in timestamp order.'
      properties:
        session_id:
          anyOf:
          - maxLength: 200
            pattern: \S
            type: string
          - type: 'null'
          default: null
          description: Session (omit for a stateless raw estimate).
          title: Session Id
        model:
          anyOf:
          - maxLength: 200
            pattern: \S
            type: string
          - type: 'null'
          default: null
          description: Model id or 'id@version' (stateless calls; a session's frames go to its own version).
          title: Model
        array:
          anyOf:
          - enum:
            - ULA
            - URA
            - DIS
            type: string
          - type: 'null'
          default: null
          description: Array (stateless).
          title: Array
        frames:
          items:
            $ref: '#/components/schemas/LocateFrame'
          minItems: 1
          title: Frames
          type: array
      required:
      - frames
      title: LocateBatchRequest
      type: object
    LocateFrame:
      additionalProperties: false
      properties:
        timestamp:
          anyOf:
          - description: s, in [0, 10,000,000,000] (Unix time reaches the bound in 2286; a clock in milliseconds
              is out of range)
            maximum: 10000000000.0
            minimum: 0.0
            type: number
          - type: 'null'
          default: null
          description: 'Frame time, s, in [0, 10,000,000,000]: required in a session (it orders the frames,
            and the same timestamp with the same features is a retry, answered as before; with others,
            a 409); a stateless frame without one is answered at 0.'
          title: Timestamp
        odometry:
          anyOf:
          - $ref: '#/components/schemas/Odometry'
          - type: 'null'
          default: null
          description: The robot's wheel odometry at the frame's time.
        csi:
          anyOf:
          - $ref: '#/components/schemas/PolarCsi'
          - $ref: '#/components/schemas/CartesianCsi'
          title: Csi
      required:
      - csi
      title: LocateFrame
      type: object
    LocateRequest:
      additionalProperties: false
      description: One frame (``application/json`` or ``application/msgpack``).
      properties:
        timestamp:
          anyOf:
          - description: s, in [0, 10,000,000,000] (Unix time reaches the bound in 2286; a clock in milliseconds
              is out of range)
            maximum: 10000000000.0
            minimum: 0.0
            type: number
          - type: 'null'
          default: null
          description: 'Frame time, s, in [0, 10,000,000,000]: required in a session (it orders the frames,
            and the same timestamp with the same features is a retry, answered as before; with others,
            a 409); a stateless frame without one is answered at 0.'
          title: Timestamp
        odometry:
          anyOf:
          - $ref: '#/components/schemas/Odometry'
          - type: 'null'
          default: null
          description: The robot's wheel odometry at the frame's time.
        csi:
          anyOf:
          - $ref: '#/components/schemas/PolarCsi'
          - $ref: '#/components/schemas/CartesianCsi'
          title: Csi
        session_id:
          anyOf:
          - maxLength: 200
            pattern: \S
            type: string
          - type: 'null'
          default: null
          description: Session (omit for a stateless raw estimate).
          title: Session Id
        model:
          anyOf:
          - maxLength: 200
            pattern: \S
            type: string
          - type: 'null'
          default: null
          description: Model id or 'id@version' (stateless calls; a session's frames go to its own version).
          title: Model
        array:
          anyOf:
          - enum:
            - ULA
            - URA
            - DIS
            type: string
          - type: 'null'
          default: null
          description: Array (stateless).
          title: Array
      required:
      - csi
      title: LocateRequest
      type: object
    Odometry:
      additionalProperties: false
      description: 'Wheel odometry as nav_msgs/Odometry''s twist carries it: forward speed and turn rate

        (``twist.twist.linear.x``, ``twist.twist.angular.z``) with their variances

        (``twist.covariance[0]`` and ``[35]``).'
      properties:
        v:
          description: Forward speed, m/s.
          maximum: 10.0
          minimum: -10.0
          title: V
          type: number
        omega:
          description: Turn rate, rad/s, counter-clockwise.
          maximum: 100.0
          minimum: -100.0
          title: Omega
          type: number
        v_var:
          description: Variance of v, (m/s)^2, at least 1e-12.
          maximum: 1000000.0
          minimum: 1.0e-12
          title: V Var
          type: number
        omega_var:
          description: Variance of omega, (rad/s)^2, at least 1e-12.
          maximum: 1000000.0
          minimum: 1.0e-12
          title: Omega Var
          type: number
      required:
      - v
      - omega
      - v_var
      - omega_var
      title: Odometry
      type: object
    PolarCsi:
      additionalProperties: false
      description: One frame's CSI as modulus and argument, each [A][100].
      properties:
        modulus:
          items:
            items:
              maximum: 3.4028234663852886e+38
              minimum: 0.0
              type: number
            maxItems: 100
            minItems: 100
            type: array
          maxItems: 64
          minItems: 1
          title: Modulus
          type: array
        argument:
          description: radians
          items:
            items:
              maximum: 3.4028234663852886e+38
              minimum: -3.4028234663852886e+38
              type: number
            maxItems: 100
            minItems: 100
            type: array
          maxItems: 64
          minItems: 1
          title: Argument
          type: array
      required:
      - modulus
      - argument
      title: PolarCsi
      type: object
  securitySchemes:
    APIKeyHeader:
      type: apiKey
      description: Required by a server started with API keys (HYNN_API_KEYS, hynn serve --api-keys-file);
        a server without keys accepts every request.
      in: header
      name: X-API-Key
