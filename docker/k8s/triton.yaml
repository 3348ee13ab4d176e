# NVIDIA Triton on two GPU nodes, one Deployment + Service each: the gateway lists both
# (CSP_SERVER_ENGINE=triton://csp-triton-a:8001,triton://csp-triton-b:8001) and fails over
# between them itself (health, least-outstanding routing, retry, circuit breaker). One Service
# per host, not one Service over both: a gRPC channel sticks to one pod behind a ClusterIP, so
# the gateway must see the hosts to route around a dead one. More hosts: copy a pair below.
#
# The model repository is the `onnxruntime` kind, written from the gateway's bundle with
#   csp-triton repo --bundle BUNDLE --out REPO --gpus 0 --instances 2
# into the PersistentVolumeClaim csp-triton-models (ReadOnlyMany). A new version written there
# is loaded by Triton's repository polling; the gateway's replies then carry it.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: csp-triton-a
  labels: {app.kubernetes.io/name: csp-triton, app.kubernetes.io/instance: csp-triton-a}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/instance: csp-triton-a}
  template:
    metadata:
      labels: {app.kubernetes.io/name: csp-triton, app.kubernetes.io/instance: csp-triton-a}
    spec:
      affinity:
        podAntiAffinity: # the two Tritons on different nodes: one node's failure leaves one
          requiredDuringSchedulingIgnoredDuringExecution:
            - labelSelector:
                matchLabels: {app.kubernetes.io/name: csp-triton}
              topologyKey: kubernetes.io/hostname
      terminationGracePeriodSeconds: 30
      containers:
        - name: triton
          image: nvcr.io/nvidia/tritonserver:25.08-py3
          args:
            - tritonserver
            - --model-repository=/models
            - --model-control-mode=poll
            - --repository-poll-secs=10
            - --grpc-port=8001
            - --http-port=8000
            - --metrics-port=8002
            - --exit-timeout-secs=20
          ports:
            - {name: http, containerPort: 8000}
            - {name: grpc, containerPort: 8001}
            - {name: metrics, containerPort: 8002}
          resources:
            limits: {nvidia.com/gpu: 1}
          startupProbe: # loading (and TensorRT engine building) can take minutes
            httpGet: {path: /v2/health/ready, port: http}
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            httpGet: {path: /v2/health/ready, port: http}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /v2/health/live, port: http}
            periodSeconds: 10
            failureThreshold: 3
          volumeMounts:
            - {name: models, mountPath: /models, readOnly: true}
            - {name: shm, mountPath: /dev/shm}
      volumes:
        - name: models
          persistentVolumeClaim: {claimName: csp-triton-models, readOnly: true}
        - name: shm # the Python backend and pinned buffers use shared memory
          emptyDir: {medium: Memory, sizeLimit: 1Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: csp-triton-a
  labels: {app.kubernetes.io/name: csp-triton}
spec:
  selector: {app.kubernetes.io/instance: csp-triton-a}
  ports:
    - {name: grpc, port: 8001, targetPort: grpc}
    - {name: metrics, port: 8002, targetPort: metrics}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: csp-triton-b
  labels: {app.kubernetes.io/name: csp-triton, app.kubernetes.io/instance: csp-triton-b}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/instance: csp-triton-b}
  template:
    metadata:
      labels: {app.kubernetes.io/name: csp-triton, app.kubernetes.io/instance: csp-triton-b}
    spec:
      affinity:
        podAntiAffinity:
          requiredDuringSchedulingIgnoredDuringExecution:
            - labelSelector:
                matchLabels: {app.kubernetes.io/name: csp-triton}
              topologyKey: kubernetes.io/hostname
      terminationGracePeriodSeconds: 30
      containers:
        - name: triton
          image: nvcr.io/nvidia/tritonserver:25.08-py3
          args:
            - tritonserver
            - --model-repository=/models
            - --model-control-mode=poll
            - --repository-poll-secs=10
            - --grpc-port=8001
            - --http-port=8000
            - --metrics-port=8002
            - --exit-timeout-secs=20
          ports:
            - {name: http, containerPort: 8000}
            - {name: grpc, containerPort: 8001}
            - {name: metrics, containerPort: 8002}
          resources:
            limits: {nvidia.com/gpu: 1}
          startupProbe:
            httpGet: {path: /v2/health/ready, port: http}
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            httpGet: {path: /v2/health/ready, port: http}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /v2/health/live, port: http}
            periodSeconds: 10
            failureThreshold: 3
          volumeMounts:
            - {name: models, mountPath: /models, readOnly: true}
            - {name: shm, mountPath: /dev/shm}
      volumes:
        - name: models
          persistentVolumeClaim: {claimName: csp-triton-models, readOnly: true}
        - name: shm
          emptyDir: {medium: Memory, sizeLimit: 1Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: csp-triton-b
  labels: {app.kubernetes.io/name: csp-triton}
spec:
  selector: {app.kubernetes.io/instance: csp-triton-b}
  ports:
    - {name: grpc, port: 8001, targetPort: grpc}
    - {name: metrics, port: 8002, targetPort: metrics}
