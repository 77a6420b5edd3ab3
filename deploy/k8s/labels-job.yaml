# SemanticKITTI's SSC ground truth for one labelled sequence as a Kubernetes Indexed Job: pod i builds
# shard i of LMSC_SHARDS (= completions) of the frames; all pods write one voxels/ directory.
apiVersion: batch/v1
kind: Job
metadata:
  name: lmsc-labels-00
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: lmsc
          image: debian:bookworm-slim
          command:
            - /shared/lmsc/bin/trainer
            - ssc-labels
            - --sequence=/shared/semantickitti/sequences/00
            - --threads=4
          env:
            - name: LMSC_SHARDS
              value: "8"
            - name: LD_LIBRARY_PATH
              value: /shared/lmsc/lib/torch
          resources:
            requests: { cpu: "4", memory: 8Gi }
          volumeMounts:
            - { name: shared, mountPath: /shared }
      volumes:
        - name: shared
          persistentVolumeClaim: { claimName: lmsc-shared }
