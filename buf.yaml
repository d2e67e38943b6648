# buf configuration: lint and breaking-change rules for the handmodel.v1 contract.
version: v2
modules:
  - path: proto
lint:
  use:
    - STANDARD
    - COMMENTS
  except:
    # The API follows Google's AIP resource style: Get/Delete answer the resource or Empty, and
    # several RPCs share a request or response type.
    - RPC_REQUEST_STANDARD_NAME
    - RPC_RESPONSE_STANDARD_NAME
    - RPC_REQUEST_RESPONSE_UNIQUE
breaking:
  use:
    - FILE
