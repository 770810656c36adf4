openapi: 3.1.0
info:
  title: roimesh
  version: 0.1.0
  summary: Region-of-interest octree meshing and registration repair as jobs.
  description: |
    Submit a meshing job (an organ surface, regions of interest, a node budget) or a repair
    job (a volume mesh moved by a registration), follow it, download the mesh and its quality
    report. Inputs are checked at submission (422 with the validator's message); an accepted
    job (202) is persisted and survives a restart of the server.

    Errors are RFC 9457 problem details (`application/problem+json`) with a stable `code`.
    When the server runs with bearer tokens, every `/v1` request needs
    `Authorization: Bearer <token>`; a tenant sees only its own jobs (another tenant's job is 404).
    A job's `links.view` is a signed link to its page in a browser: its `access` query
    parameter opens that job's page, events, report, preview and mesh (GET only) until it
    expires (`--view-link-ttl`), and nothing else.
  license:
    name: MIT OR Apache-2.0
servers:
  - url: http://127.0.0.1:8080
security:
  - {}
  - bearer: []
  - access: []
paths:
  /:
    get:
      operationId: frontPage
      summary: The front page (HTML)
      description: |
        The tenant's recent jobs and a form to submit one. The page holds no data: its
        script asks for a token when the API answers 401 and keeps it in the tab's
        session storage.
      security: []
      tags: [pages]
      responses:
        '200':
          description: The page.
          content:
            text/html:
              schema:
                type: string
  /assets/{file}:
    get:
      operationId: asset
      summary: A script or style sheet of the pages, served from the binary
      security: []
      tags: [pages]
      parameters:
        - name: file
          in: path
          required: true
          schema:
            type: string
            enum: [app.css, index.js, job.js, viewer.js]
      responses:
        '200':
          description: The file.
          content:
            text/javascript:
              schema:
                type: string
            text/css:
              schema:
                type: string
        '404':
          $ref: '#/components/responses/Problem'
  /v1/jobs/{id}/view:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      operationId: jobPage
      summary: The job's page (HTML)
      description: |
        Live status and progress (from the event stream), and once the job has succeeded
        its summary, the scaled Jacobian's histogram per cell type, warnings, downloads and a
        3D view drawn from `/preview`. Open it by `links.view` (a signed link); another
        tenant's job is 404, an expired link 401 `link_expired`.
      tags: [pages]
      responses:
        '200':
          description: The page.
          content:
            text/html:
              schema:
                type: string
        '401':
          $ref: '#/components/responses/Problem'
        '404':
          $ref: '#/components/responses/Problem'
  /v1/jobs/{id}/preview:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      operationId: jobPreview
      summary: A compact binary preview of the mesh for a browser to draw
      description: |
        The boundary faces, the faces of the 100 worst cells by scaled Jacobian and, with
        `clip`, the cells a plane cuts (whole cells: a crinkle clip), as triangles with their
        cell's scaled Jacobian and region. Little-endian: `RMPV`, u32 version 1, u32 header
        length, a JSON header (`points`, `boundary_triangles`, `worst_triangles`,
        `clip_triangles`, `bounds`, `cells`, `worst_cells`, `min_scaled_jacobian`, `clip`)
        zero-padded to 4 bytes, then positions f32 × 3·points, triangles u32 × 3·T,
        quality f32 × T, region u8 × T (1 in a RoI) padded to 4 bytes, T the three triangle
        counts together (docs/formats.md, "Preview").
      tags: [results]
      parameters:
        - name: clip
          in: query
          required: false
          description: '`axis:fraction`, the axis x, y or z and the plane at that fraction of the bounding box (`x:0.5`).'
          schema:
            type: string
            pattern: '^[xyz]:[0-9.]+$'
      responses:
        '200':
          description: The preview.
          content:
            application/octet-stream:
              schema:
                type: string
                format: binary
        '400':
          $ref: '#/components/responses/Problem'
        '401':
          $ref: '#/components/responses/Problem'
        '404':
          $ref: '#/components/responses/Problem'
        '409':
          $ref: '#/components/responses/Problem'
  /v1/jobs:
    post:
      operationId: submitMeshJob
      summary: Submit a meshing job
      description: |
        `multipart/form-data` as curl sends it
        (`curl -F surface=@brain.stl -F roi=@tumour.off -F node_budget=2000 -F 'options={"cube_root":true}'`)
        or `application/json` with the surface inline. The surface format comes from the file
        name's extension (`off`, `stl`, `obj`, ...) or from `surface_format`. File parts stream
        to the server's disk as they arrive (large surfaces belong in a form, not in JSON, which
        is parsed in memory); text parts are at most 16 MiB (413 `field_too_large`).
      tags: [jobs]
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [surface, node_budget]
              properties:
                surface:
                  type: string
                  contentMediaType: application/octet-stream
                  description: >-
                    The closed organ surface (a file; its extension names its format: off, stl,
                    obj, ply), or a label image (nii, nii.gz, nrrd, seg.nrrd) whose labels are
                    the organ: its surface is made from them (see `labels`, `label_options`).
                surface_format:
                  type: string
                  description: The surface format when the file name has no extension.
                roi:
                  type: array
                  maxItems: 32
                  description: |
                    Regions of interest, repeatable: a closed surface file, or a JSON RoiSpec
                    (or a JSON array of them) as a text field; at most 32 in all.
                  items:
                    type: string
                node_budget:
                  type: integer
                  minimum: 1
                options:
                  type: string
                  description: JSON of MeshOptions.
                labels:
                  type: string
                  description: >-
                    With a label image: the labels that are the organ, `3,42` or a JSON array of
                    values and segment names (default every non-zero label).
                label_options:
                  type: string
                  description: JSON of LabelOptions.
            encoding:
              roi:
                style: form
                explode: true
          application/json:
            schema:
              $ref: '#/components/schemas/MeshSubmission'
      parameters:
        - $ref: '#/components/parameters/IdempotencyKey'
      responses:
        '200':
          $ref: '#/components/responses/Replayed'
        '202':
          $ref: '#/components/responses/Accepted'
        '400':
          $ref: '#/components/responses/Problem'
        '401':
          $ref: '#/components/responses/Problem'
        '413':
          $ref: '#/components/responses/Problem'
        '415':
          $ref: '#/components/responses/Problem'
        '422':
          $ref: '#/components/responses/Problem'
        '429':
          $ref: '#/components/responses/Busy'
        '503':
          $ref: '#/components/responses/Busy'
        '507':
          $ref: '#/components/responses/Busy'
    get:
      operationId: listJobs
      summary: The tenant's jobs, newest first
      tags: [jobs]
      parameters:
        - name: status
          in: query
          schema:
            $ref: '#/components/schemas/JobStatus'
        - name: limit
          in: query
          schema:
            type: integer
            minimum: 1
            maximum: 100
            default: 20
        - name: cursor
          in: query
          description: The `next_cursor` of the previous page (opaque).
          schema:
            type: string
      responses:
        '200':
          description: One page of jobs.
          content:
            application/json:
              schema:
                type: object
                required: [jobs, next_cursor]
                properties:
                  jobs:
                    type: array
                    items:
                      $ref: '#/components/schemas/Job'
                  next_cursor:
                    type: [string, 'null']
                    description: Pass as `cursor` for the next page; null on the last page.
        '400':
          $ref: '#/components/responses/Problem'
        '401':
          $ref: '#/components/responses/Problem'
  /v1/repair-jobs:
    post:
      operationId: submitRepairJob
      summary: Submit a repair job
      description: |
        Upload a volume mesh whose nodes a registration moved
        (`curl -F mesh=@registered.vtu -F 'options={"threshold":30,"boundary":"slide"}'`) or send
        JSON `{"mesh": {"format": "vtk", "content": "..."}}` (`content_base64` for binary files).
        The result is the repaired mesh and the before/after report.
      tags: [jobs]
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [mesh]
              properties:
                mesh:
                  type: string
                  contentMediaType: application/octet-stream
                mesh_format:
                  type: string
                  enum: [vtu, vtk, msh, inp, feb]
                options:
                  type: string
                  description: JSON of RepairOptions.
          application/json:
            schema:
              $ref: '#/components/schemas/RepairSubmission'
      parameters:
        - $ref: '#/components/parameters/IdempotencyKey'
      responses:
        '200':
          $ref: '#/components/responses/Replayed'
        '202':
          $ref: '#/components/responses/Accepted'
        '400':
          $ref: '#/components/responses/Problem'
        '401':
          $ref: '#/components/responses/Problem'
        '413':
          $ref: '#/components/responses/Problem'
        '415':
          $ref: '#/components/responses/Problem'
        '422':
          $ref: '#/components/responses/Problem'
        '429':
          $ref: '#/components/responses/Busy'
        '503':
          $ref: '#/components/responses/Busy'
        '507':
          $ref: '#/components/responses/Busy'
  /v1/jobs/{id}:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      operationId: getJob
      summary: A job's state, progress, error or summary
      tags: [jobs]
      responses:
        '200':
          description: The job.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '401':
          $ref: '#/components/responses/Problem'
        '404':
          $ref: '#/components/responses/Problem'
    delete:
      operationId: deleteJob
      summary: Delete a finished job and its files
      description: |
        Only a job that has ended (succeeded, failed or cancelled) is deleted;
        a queued or running one is a 409 `job_not_finished` — cancel it first
        with `POST /v1/jobs/{id}/cancel`. Deleting is never cancelling, so a
        retried DELETE cannot remove a job a first request only meant to stop.
      tags: [jobs]
      responses:
        '204':
          description: The finished job and its files were deleted.
        '401':
          $ref: '#/components/responses/Problem'
        '404':
          $ref: '#/components/responses/Problem'
        '409':
          $ref: '#/components/responses/Problem'
  /v1/jobs/{id}/cancel:
    parameters:
      - $ref: '#/components/parameters/JobId'
    post:
      operationId: cancelJob
      summary: Cancel a queued or running job
      description: |
        Idempotent: a job already cancelled answers 200 with its state; a job
        that succeeded or failed is a 409 `job_finished`. The cancellation is
        recorded durably, so a restart cancels the job instead of running it again.
      tags: [jobs]
      responses:
        '200':
          description: The job is cancelled.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '202':
          description: Cancellation requested; the run stops at its next checkpoint (follow it on `/events`).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '401':
          $ref: '#/components/responses/Problem'
        '404':
          $ref: '#/components/responses/Problem'
        '409':
          $ref: '#/components/responses/Problem'
  /v1/jobs/{id}/events:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      operationId: jobEvents
      summary: Server-Sent Events of the job until it ends
      description: |
        First a `status` event with the current state, then `progress` events
        (`{"id", "stage", "fraction"}`) and `status` events (`{"id", "status", "error"}`);
        the stream closes after the terminal status.
      tags: [jobs]
      responses:
        '200':
          description: The event stream.
          content:
            text/event-stream:
              schema:
                type: string
        '401':
          $ref: '#/components/responses/Problem'
        '404':
          $ref: '#/components/responses/Problem'
  /v1/jobs/{id}/mesh:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      operationId: downloadMesh
      summary: The resulting volume mesh
      description: |
        `?format=` wins, else the best match of `Accept` among the media types below, else VTU.
        Every format carries the cell tags (region, per-RoI id, on-boundary), and VTU, legacy
        VTK and MSH the quality fields (scaled Jacobian, Jacobian ratio, aspect ratio, valid)
        and, for a repair, each node's displacement; each file's header names its units, the
        roimesh version and the job id. INP and FEB are solver decks (CalculiX/Abaqus, FEBio
        4.0) with element sets per region and RoI and the boundary's node sets and surfaces.
        Every answer carries `ETag` and `Last-Modified`; `Range` gives a part (206) and
        `If-None-Match` with the current tag a 304, so an interrupted download resumes.
        Like every `/v1` answer, it carries `Cache-Control: no-store` (patient anatomy).
      tags: [results]
      parameters:
        - name: format
          in: query
          schema:
            type: string
            enum: [vtu, vtk, msh, inp, feb]
      responses:
        '200':
          description: The mesh file.
          content:
            application/vnd.vtk.vtu+xml:
              schema:
                type: string
            application/vnd.vtk.legacy:
              schema:
                type: string
            application/vnd.gmsh.msh:
              schema:
                type: string
            application/vnd.abaqus.inp:
              schema:
                type: string
            application/vnd.febio.feb+xml:
              schema:
                type: string
        '400':
          $ref: '#/components/responses/Problem'
        '401':
          $ref: '#/components/responses/Problem'
        '404':
          $ref: '#/components/responses/Problem'
        '206':
          description: The requested byte range of the mesh file.
        '304':
          description: The mesh is the one the client holds (`If-None-Match`).
        '406':
          $ref: '#/components/responses/Problem'
        '409':
          $ref: '#/components/responses/Problem'
        '416':
          description: The requested range lies outside the file.
  /v1/jobs/{id}/report:
    parameters:
      - $ref: '#/components/parameters/JobId'
    get:
      operationId: downloadReport
      summary: The quality report of the run, with its stage statistics
      description: |
        Served once the job has succeeded, and also for a job that failed after
        its run ended (a repair leaving invalid cells, `unrepaired_cells`): the
        report says which cells and regions. Answers `ETag`, `Range` as the mesh does.
      tags: [results]
      responses:
        '200':
          description: The report (the library's report type as JSON).
          content:
            application/json:
              schema:
                type: object
        '401':
          $ref: '#/components/responses/Problem'
        '404':
          $ref: '#/components/responses/Problem'
        '409':
          $ref: '#/components/responses/Problem'
  /v1/openapi.yaml:
    get:
      operationId: openapi
      summary: This description of the API
      tags: [operations]
      responses:
        '200':
          description: The OpenAPI document.
          content:
            application/yaml:
              schema:
                type: string
        '401':
          $ref: '#/components/responses/Problem'
  /healthz:
    get:
      operationId: healthz
      summary: Liveness
      security: []
      tags: [operations]
      responses:
        '200':
          description: The process answers.
          content:
            application/json:
              schema:
                type: object
                properties:
                  status:
                    const: ok
  /readyz:
    get:
      operationId: readyz
      summary: Readiness (the store answers, every worker runs, the data directory has room)
      description: With a shared PostgreSQL store (`--database-url`), 503 while the database cannot be reached; `queue_depth` is then the whole store's, every replica's queued jobs.
      security: []
      tags: [operations]
      responses:
        '200':
          description: Ready.
          content:
            application/json:
              schema:
                type: object
                properties:
                  status:
                    const: ready
                  workers:
                    type: integer
                  running:
                    type: integer
                  queue_depth:
                    type: integer
                  queue_capacity:
                    type: integer
        '503':
          $ref: '#/components/responses/Busy'
  /metrics:
    get:
      operationId: metrics
      summary: Prometheus metrics (jobs by state, queue depth, stage and job durations, responses)
      security: []
      tags: [operations]
      responses:
        '200':
          description: Prometheus text format 0.0.4.
          content:
            text/plain:
              schema:
                type: string
components:
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
    access:
      type: apiKey
      in: query
      name: access
      description: A job link's capability (`links.view`), for that job's GET routes only.
  parameters:
    IdempotencyKey:
      name: Idempotency-Key
      in: header
      description: |
        1 to 255 visible ASCII characters. The same key with the same request within 24 hours
        returns the job it created (200, its `Location`), across restarts; the same key with a
        different request is a 422 `idempotency_key_reused`. Keys belong to their tenant. The
        request is compared by what it asks for (files, RoIs, budget, options), not by its bytes,
        so a multipart retry with a new boundary matches.
      required: false
      schema:
        type: string
        minLength: 1
        maxLength: 255
    JobId:
      name: id
      in: path
      required: true
      schema:
        type: string
        format: uuid
  responses:
    Replayed:
      description: A retry of an earlier submission with the same `Idempotency-Key`; the job it created.
      headers:
        Location:
          schema:
            type: string
        Idempotent-Replayed:
          schema:
            type: string
            enum: ['true']
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Job'
    Accepted:
      description: The job is persisted and queued.
      headers:
        Location:
          description: /v1/jobs/{id}
          schema:
            type: string
      content:
        application/json:
          schema:
            $ref: '#/components/schemas/Job'
    Problem:
      description: An error.
      content:
        application/problem+json:
          schema:
            $ref: '#/components/schemas/Problem'
    Busy:
      description: Too busy (queue full), not ready, the job database unreachable (503 `store_unavailable`, nothing stored or changed), or no room on the server's disk (507 `storage_full`, nothing stored); retry after the given seconds.
      headers:
        Retry-After:
          schema:
            type: integer
      content:
        application/problem+json:
          schema:
            $ref: '#/components/schemas/Problem'
  schemas:
    JobStatus:
      type: string
      enum: [queued, running, succeeded, failed, cancelled]
    Job:
      type: object
      required: [id, kind, status, progress, created_at, started_at, finished_at, error, summary, links]
      properties:
        id:
          type: string
          format: uuid
        kind:
          type: string
          enum: [mesh, repair]
        status:
          $ref: '#/components/schemas/JobStatus'
        progress:
          type: object
          properties:
            stage:
              type: [string, 'null']
              description: The pipeline stage (reading, octree, ..., writing; done when succeeded).
            fraction:
              type: number
              minimum: 0
              maximum: 1
        created_at:
          type: string
          format: date-time
        started_at:
          type: [string, 'null']
          format: date-time
        finished_at:
          type: [string, 'null']
          format: date-time
        attempts:
          type: integer
          description: Runs started (a restart re-runs an interrupted job; a run that could not write its results for want of space runs again once there is room, up to three runs).
        error:
          description: Why a job failed or was cancelled; on a queued job, why it waits (`storage_full` - it runs again by itself once the data directory has room).
          oneOf:
            - type: 'null'
            - type: object
              required: [code, message]
              properties:
                code:
                  type: string
                message:
                  type: string
        summary:
          description: For a succeeded job; node and cell counts, bounds, run time.
          oneOf:
            - type: 'null'
            - type: object
              properties:
                nodes:
                  type: integer
                cells:
                  type: integer
                cells_by_kind:
                  type: object
                  additionalProperties:
                    type: integer
                boundary_nodes:
                  type: integer
                bounds:
                  type: object
                run_seconds:
                  type: number
        links:
          type: object
          properties:
            self:
              type: string
            events:
              type: string
            mesh:
              type: string
            report:
              type: string
            preview:
              type: string
            view:
              description: The job's page, signed for this job (`?access=`); it expires after `--view-link-ttl`.
              type: string
    InlineSurface:
      description: A surface as arrays, or a file's content with its format.
      oneOf:
        - type: object
          required: [vertices, triangles]
          additionalProperties: false
          properties:
            vertices:
              type: array
              items:
                type: array
                items:
                  type: number
                minItems: 3
                maxItems: 3
            triangles:
              type: array
              items:
                type: array
                items:
                  type: integer
                  minimum: 0
                minItems: 3
                maxItems: 3
        - type: object
          required: [format]
          additionalProperties: false
          properties:
            format:
              type: string
              examples: [off, stl, obj, nii.gz, nrrd]
            content:
              type: string
            content_base64:
              type: string
              contentEncoding: base64
    RoiSpec:
      oneOf:
        - type: object
          required: [type, min, max]
          properties:
            type:
              const: box
            min:
              $ref: '#/components/schemas/Vec3'
            max:
              $ref: '#/components/schemas/Vec3'
        - type: object
          required: [type, centre, radius]
          properties:
            type:
              const: sphere
            centre:
              $ref: '#/components/schemas/Vec3'
            radius:
              type: number
              exclusiveMinimum: 0
        - type: object
          required: [type, a, b, radius]
          properties:
            type:
              const: capsule
            a:
              $ref: '#/components/schemas/Vec3'
            b:
              $ref: '#/components/schemas/Vec3'
            radius:
              type: number
              exclusiveMinimum: 0
        - type: object
          description: >-
            Labels of the label image given as the surface (a tumour segmented with the
            brain): their own surface is the RoI. With a triangle surface: 422 invalid_roi.
          required: [type]
          additionalProperties: false
          properties:
            type:
              const: label
            value:
              description: A label value or a .seg.nrrd segment name.
              type: [integer, string]
            values:
              type: array
              minItems: 1
              items:
                type: [integer, string]
        - description: A closed surface RoI, inline.
          allOf:
            - type: object
              required: [type]
              properties:
                type:
                  const: surface
            - $ref: '#/components/schemas/InlineSurface'
    Vec3:
      type: array
      items:
        type: number
      minItems: 3
      maxItems: 3
    MeshOptions:
      type: object
      additionalProperties: false
      properties:
        background_level:
          type: [integer, 'null']
          minimum: 0
          maximum: 8
          description: >-
            Octree level outside the RoIs (root = 0). Default: 3 for a mesh fitted by a buffer
            layer (refined wherever the domain is thinner than three cells), else chosen from the
            budget.
        cube_root:
          type: [boolean, 'null']
          description: >-
            The octree root: the smallest enclosing cube (true) or the surface's bounding box
            (false). Default: the cube for the buffer layer (isotropic cells), the box otherwise.
        fit:
          description: >-
            The surface fitting after the transitions (thesis 3.3.7), on by default: omitted,
            `true` or `{}` fit with the default options (a buffer layer); `false` or `null` return
            the octree mesh, its boundary a staircase around the surface (`null` keeps the
            meaning it had before fitting was the default). The node budget holds for the fitted
            mesh. A fit that would leave an inverted cell fails the job (code meshing_failed).
          oneOf:
            - type: boolean
            - type: 'null'
            - $ref: '#/components/schemas/FitOptions'
        surface_share:
          type: [number, 'null']
          minimum: 0
          maximum: 1
          description: >-
            Share of the node budget the surface refinement may add at most between the
            background and the RoI refinement: octree leaves where the surface departs most from
            a plane (folds, sulci, sharp edges) are split first, down to the surface tolerance.
            Omitted or `null`: 0 (off) without `fit`, 0.25 for the buffer layer, 0.3 for the other
            strategies. Out of range: 422 invalid_options.
        surface_tolerance:
          type: [number, 'null']
          exclusiveMinimum: 0
          description: >-
            The surface error (model units) the refinement of a layered mesh aims at far from the
            RoIs, a quarter of it inside and near them, within its share of the budget. Omitted or
            `null`: 0.5% of the surface's bounding-box diagonal.
        units:
          type: [string, 'null']
          pattern: '^[A-Za-z0-9µ./_^-]{1,32}$'
          description: >-
            The length unit of the coordinates (`mm`, `m`, ...), written with the roimesh version
            and the job id into every mesh file's header or field data and into the report's
            `provenance`; it changes nothing else. Omitted or `null`: `unknown`. Anything else
            than 1 to 32 letters, digits, µ and `. / _ ^ -`: 422 invalid_options.
    FitOptions:
      type: object
      additionalProperties: false
      properties:
        strategy:
          type: string
          enum: [layer, relaxation, projection, damped_projection]
          default: layer
          description: >-
            layer: the octree mesh cut back to a core inside the surface and one buffer layer of
            hexahedra and prisms onto it (no cell with two faces on the surface, no added centre
            nodes). The others split the boundary cells into tetrahedra and move their nodes:
            relaxation: algorithm 3 (linear elastic tetrahedra, boundary driven in steps);
            projection: boundary nodes to their closest point (figure 3.22); damped_projection:
            5.2.2, inner rings follow part of the outer ring's displacement.
        keep_roi_nodes_in_roi:
          type: boolean
          default: false
          description: Inner nodes whose cells are all RoI cells do not follow the boundary.
        max_steps:
          type: integer
          minimum: 1
          maximum: 1000
          default: 2
          description: Relaxation, MAX_STEP (each step one solve and, if cells were stiffened, one redo).
        max_stiffness_factor:
          type: number
          minimum: 1
          default: 64
          description: Relaxation, the cap on an element's stiffness as a multiple of the initial one.
        relaxation_rings:
          type: integer
          minimum: 0
          maximum: 1000
          default: 4
          description: >-
            Relaxation, the rings of inner nodes behind the boundary that the mechanical model
            relaxes; deeper nodes hold still. 0 relaxes every inner node (the thesis' model).
        damping:
          type: number
          minimum: 0
          maximum: 1
          default: 0.5
        damping_rings:
          type: integer
          minimum: 0
          maximum: 64
          default: 3
        min_scaled_jacobian:
          type: number
          exclusiveMinimum: -1
          exclusiveMaximum: 1
          default: 0.25
          description: The quality stage's target scaled Jacobian.
        max_aspect_ratio:
          type: number
          minimum: 1
          default: 16
          description: The quality stage's target tetrahedron aspect ratio coefficient.
        max_quality_sweeps:
          type: integer
          minimum: 0
          maximum: 10000
          default: 60
        capture_tolerance:
          type: number
          minimum: 0
          exclusiveMaximum: 0.5
          default: 0.002
          description: >-
            Vertex capture (layer): boundary nodes move onto the input's vertices farther than
            this share of the surface's bounding-box diagonal from the boundary (a quarter of it
            inside the RoIs); 0 turns it off.
    MeshSubmission:
      type: object
      required: [surface, node_budget]
      additionalProperties: false
      properties:
        surface:
          $ref: '#/components/schemas/InlineSurface'
        rois:
          type: array
          maxItems: 32
          items:
            $ref: '#/components/schemas/RoiSpec'
        roi:
          description: One RoI or an array (same as `rois`).
          maxItems: 32
        node_budget:
          type: integer
          minimum: 1
          description: The hard maximum of mesh nodes (at most --max-node-budget).
        options:
          $ref: '#/components/schemas/MeshOptions'
        labels:
          description: >-
            With a label image as `surface` (`{"format": "nii.gz", "content_base64": ...}`):
            the labels that are the organ, values or .seg.nrrd segment names (default every
            non-zero label). With a triangle surface: 422 invalid_labels.
          type: array
          items:
            type: [integer, string]
        label_options:
          $ref: '#/components/schemas/LabelOptions'
    LabelOptions:
      type: object
      additionalProperties: false
      description: >-
        How the surface is made from a label image: marching tetrahedra on the voxel centres,
        then constrained smoothing (each vertex stays between the inside and outside voxel
        centres it separates) and the labelled voxels' volume restored.
      properties:
        smoothing_steps:
          type: integer
          minimum: 0
          maximum: 500
          default: 40
          description: Taubin smoothing steps (0 leaves the voxel-edge midpoints, a staircase).
        min_component_share:
          type: number
          minimum: 0
          exclusiveMaximum: 1
          default: 0.001
          description: Components enclosing less than this share of the largest are dropped (with a warning).
        coordinates:
          type: string
          enum: [RAS, LPS]
          default: RAS
          description: >-
            The world convention of the mesh (NIfTI's RAS or DICOM's LPS); RoI shapes and files
            are taken in it. NRRD images in LPS are converted.
    RepairOptions:
      type: object
      additionalProperties: false
      properties:
        threshold:
          type: number
          minimum: 1
          default: 30
          description: Jacobian ratio at or above which a cell is poor (ANSYS uses 30).
        boundary:
          type: string
          enum: [fixed, slide]
          default: slide
        units:
          type: [string, 'null']
          pattern: '^[A-Za-z0-9µ./_^-]{1,32}$'
          description: >-
            The length unit of the coordinates (`mm`, `m`, ...), written with the roimesh version
            and the job id into every mesh file's header or field data and into the report's
            `provenance`; it changes nothing else. Omitted or `null`: `unknown`. Anything else
            than 1 to 32 letters, digits, µ and `. / _ ^ -`: 422 invalid_options.
    RepairSubmission:
      type: object
      required: [mesh]
      additionalProperties: false
      properties:
        mesh:
          type: object
          required: [format]
          properties:
            format:
              type: string
              enum: [vtu, vtk, msh, inp, feb]
            content:
              type: string
            content_base64:
              type: string
              contentEncoding: base64
        options:
          $ref: '#/components/schemas/RepairOptions'
    Problem:
      description: RFC 9457 problem details.
      type: object
      required: [type, title, status, detail, code]
      properties:
        type:
          type: string
          format: uri
          examples: ['urn:roimesh:problem:invalid_surface']
        title:
          type: string
        status:
          type: integer
        detail:
          type: string
          description: The human message (for 422, the validator's).
        code:
          type: string
          description: Stable, machine-readable. Failed jobs carry these codes in `error.code` too.
          enum:
            - bad_request
            - invalid_json
            - invalid_body
            - invalid_multipart
            - invalid_query
            - invalid_request
            - unknown_field
            - missing_field
            - unknown_format
            - invalid_options
            - invalid_surface
            - invalid_label_image
            - invalid_labels
            - invalid_roi
            - roi_outside_domain
            - invalid_mesh
            - node_budget_out_of_range
            - budget_too_small
            - meshing_failed
            - unauthorized
            - not_found
            - method_not_allowed
            - not_acceptable
            - request_timeout
            - job_not_succeeded
            - payload_too_large
            - field_too_large
            - unsupported_media_type
            - repeated_field
            - invalid_idempotency_key
            - idempotency_key_reused
            - exceeds_memory_limit
            - link_expired
            - queue_full
            - tenant_queue_full
            - job_finished
            - job_not_finished
            - not_ready
            - store_unavailable
            - storage_full
            - storage_read_only
            - cancelled
            - timeout
            - interrupted
            - unrepaired_cells
            - internal_error
        error_id:
          type: string
          description: For 500s, the id under which the cause was logged.
tags:
  - name: jobs
  - name: results
  - name: operations
