# CAPE on Kubernetes: a Deployment of stateless replicas and a Service in front of them.
#
#   kubectl apply -f docker/k8s.yaml
#   kubectl port-forward service/cape 8000:80 && curl -sS http://127.0.0.1:8000/v1/info
#
# Stateless: an MPC client sends its warm start with every /v1/plan, so the Service may send any request to
# any ready pod. Readiness = /readyz (200 once the model is loaded and warmed; 503 before, so a starting pod
# gets no traffic); liveness = /healthz (the process answers). Push the image to your registry first
# (docker build -f docker/Dockerfile -t REGISTRY/cape:cpu . && docker push REGISTRY/cape:cpu).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cape
  labels:
    app.kubernetes.io/name: cape
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: cape
  strategy:
    rollingUpdate:
      maxUnavailable: 0  # a new pod must be ready before an old one goes
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: cape
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      terminationGracePeriodSeconds: 30
      containers:
        - name: cape
          image: cape:cpu
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: CAPE_PORT
              value: "8000"
            - name: CAPE_THREADS  # = the CPU limit: more torch threads than cores only slows CEM down
              value: "2"
            - name: CAPE_MAX_BATCH
              value: "8"
            - name: CAPE_MAX_WAIT_MS
              value: "5"
            # Another checkpoint: mount it at /models (volume below) and name it here.
            # - name: CAPE_CHECKPOINT
            #   value: /models/my_robot.safetensors
            # API keys from a Secret (kubectl create secret generic cape-keys --from-literal=keys=k1,k2):
            # - name: CAPE_API_KEYS
            #   valueFrom: {secretKeyRef: {name: cape-keys, key: keys}}
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          startupProbe:  # loading + warm-up may take a while on a cold node; liveness waits for it
            httpGet:
              path: /healthz
              port: 8000
            periodSeconds: 5
            failureThreshold: 24
          readinessProbe:
            httpGet:
              path: /readyz
              port: 8000
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: 8000
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 3
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
      volumes:
        - name: models
          emptyDir: {}  # replace with a PersistentVolumeClaim or a ConfigMap/CSI volume holding checkpoints
---
apiVersion: v1
kind: Service
metadata:
  name: cape
  labels:
    app.kubernetes.io/name: cape
spec:
  selector:
    app.kubernetes.io/name: cape
  ports:
    - name: http
      port: 80
      targetPort: http
