import json, numpy as np
from PIL import Image
import os
root=os.environ.get('DATA', '.cache/datasets/patrol') + '/episodes'
H={'north':0,'south':1,'east':2,'west':3}
sw,sh,dw,dh=160,96,100,60
xs=np.minimum((2*np.arange(dw)+1)*sw//(2*dw),sw-1); ys=np.minimum((2*np.arange(dh)+1)*sh//(2*dh),sh-1)
E=[];Y=[];X=[]
for e in range(5):
    ep=f'{root}/ep{e:06d}'
    for line in open(f'{ep}/labels.jsonl'):
        d=json.loads(line)
        ex={x['name']:x for x in d['experts']}
        c=d['cameras']['cam2']
        for b in c.get('boxes',[]):
            if b['visible_fraction']<0.6: continue
            img=np.asarray(Image.open(f"{ep}/cam2/rgb/{c['frame']:06d}.png").convert('RGB'),dtype=np.float32)/255
            small=img[ys][:,xs]
            kx=(xs>=b['x0'])&(xs<=b['x1']); ky=(ys>=b['y0'])&(ys<=b['y1'])
            m=np.outer(ky,kx)[:,:,None]
            X.append((small*m)[::2,::2].ravel()); E.append(e); Y.append(H[ex[b['id']]['state']['heading']])
E=np.array(E);Y=np.array(Y);X=np.stack(X).astype(np.float32)
def logreg(X,y,Xt,k=4,it=300,lr=0.5,l2=1e-3):
    mu=X.mean(0); sd=X.std(0)+1e-3; X=(X-mu)/sd; Xt=(Xt-mu)/sd
    W=np.zeros((X.shape[1],k),np.float32); b=np.zeros(k,np.float32); Yh=np.eye(k,dtype=np.float32)[y]
    for _ in range(it):
        z=X@W+b; z-=z.max(1,keepdims=True); p=np.exp(z); p/=p.sum(1,keepdims=True)
        g=p-Yh; W-=lr*(X.T@g/len(X)+l2*W); b-=lr*g.mean(0)
    return (Xt@W+b).argmax(1), (X@W+b).argmax(1)
tr=E<4; te=E==4
pt,ptr=logreg(X[tr],Y[tr],X[te])
print('cam2 masked full frame (50x30 subsample) logreg: test',(pt==Y[te]).mean().round(3),'train',(ptr==Y[tr]).mean().round(3), X.shape)
