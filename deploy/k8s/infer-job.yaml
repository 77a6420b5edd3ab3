# Semantic scene completion over a SemanticKITTI tree as a Kubernetes Indexed Job: pod i completes
# shard i of LMSC_SHARDS (lmsc-runtime reads JOB_COMPLETION_INDEX, which the Job sets, and LMSC_SHARDS,
# which must equal `completions`). A failed pod is retried; its finished frames are skipped.
# The release binaries, libonnxruntime.so, the models and the data come from one shared volume.
apiVersion: batch/v1
kind: Job
metadata:
  name: lmsc-infer
spec:
  completionMode: Indexed
  completions: 16
  parallelism: 16
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: lmsc
          image: debian:bookworm-slim
          command:
            - /shared/lmsc/bin/lmsc-runtime
            - --models=/shared/lmsc/models
            - --scale=1_1
            - --input=/shared/semantickitti
            - --out=/shared/lmsc/predictions
            - --threads=2
            - --quiet
          env:
            - name: LMSC_SHARDS
              value: "16"
            - name: ORT_DYLIB_PATH
              value: /shared/lmsc/lib/libonnxruntime.so
          resources:
            requests: { cpu: "2", memory: 4Gi }
          volumeMounts:
            - { name: shared, mountPath: /shared }
      volumes:
        - name: shared
          persistentVolumeClaim: { claimName: lmsc-shared }
