# csp-server as the robots' gateway: auth, sessions, language, coarse-first, decoding and
# metrics here; tensor compute on the Tritons of triton.yaml. CPU only (the image of
# docker/Dockerfile, which has the Triton client). Two replicas behind one Service: each
# robot session is one gRPC stream or Zenoh session, and a gateway keeps no state a robot
# cannot re-send (the instruction comes with the observation).
#
# The bundle is the one the Triton repository was written from (the gateway refuses Triton
# models with another fingerprint); it is mounted from the PersistentVolumeClaim csp-bundle.
# The token: kubectl create secret generic csp-token --from-file=token=./token
apiVersion: apps/v1
kind: Deployment
metadata:
  name: csp-gateway
  labels: {app.kubernetes.io/name: csp-gateway}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: csp-gateway}
  template:
    metadata:
      labels: {app.kubernetes.io/name: csp-gateway}
    spec:
      terminationGracePeriodSeconds: 20 # in-flight requests finish first (CSP_SERVER_GRACE_S)
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001 # the image's numeric USER
        runAsGroup: 10001
        fsGroup: 10001 # the token secret's files are group-readable to it (defaultMode 0440)
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: gateway
          # A name, not a pullable image: build docker/Dockerfile, push it to your registry, and
          # name it in kustomization.yaml's `images` (kubectl apply -k does the replacing)
          image: csp-server
          env:
            - {name: CSP_SERVER_BUNDLE, value: /bundle}
            - {name: CSP_SERVER_ENGINE, value: "triton://csp-triton-a:8001,triton://csp-triton-b:8001"}
            - {name: CSP_SERVER_GRPC, value: "0.0.0.0:50051"}
            - {name: CSP_SERVER_HTTP, value: "0.0.0.0:8000"}
            - {name: CSP_SERVER_OPENPI, value: "0.0.0.0:8001"}
            - {name: CSP_SERVER_ZENOH_LISTEN, value: "tcp/0.0.0.0:7447"}
            - {name: CSP_SERVER_TOKEN_FILE, value: /run/secrets/csp/token}
            - {name: CSP_SERVER_MAX_BATCH, value: "16"}
            - {name: CSP_SERVER_GRACE_S, value: "15"}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: http, containerPort: 8000}
            - {name: openpi, containerPort: 8001}
            - {name: zenoh, containerPort: 7447}
          # /readyz: loaded, warmed up, and at least one Triton host up; /livez: the process runs
          startupProbe:
            httpGet: {path: /livez, port: http}
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /livez, port: http}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {memory: 2Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: bundle, mountPath: /bundle, readOnly: true}
            - {name: token, mountPath: /run/secrets/csp, readOnly: true}
            - {name: data, mountPath: /data}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: bundle
          persistentVolumeClaim: {claimName: csp-bundle, readOnly: true}
        - name: token
          secret: {secretName: csp-token, defaultMode: 0440}
        - name: data
          emptyDir: {}
        - name: tmp
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: csp-gateway
  labels: {app.kubernetes.io/name: csp-gateway}
spec:
  # LoadBalancer (or a NodePort) for robots outside the cluster; they need the token
  type: ClusterIP
  selector: {app.kubernetes.io/name: csp-gateway}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: http, port: 8000, targetPort: http}
    - {name: openpi, port: 8001, targetPort: openpi}
    - {name: zenoh, port: 7447, targetPort: zenoh}
