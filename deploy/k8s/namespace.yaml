apiVersion: v1
kind: Namespace
metadata:
  name: lunar-grasp
